"""Dataset loaders: per frame and agent, boxes in the agent's own frame plus the true pose."""

from freealign.datasets.v2xsim import AgentFrame, Frame, load_v2xsim, agent_pairs

__all__ = ["AgentFrame", "Frame", "load_v2xsim", "agent_pairs"]
