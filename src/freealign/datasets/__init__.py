"""Dataset loaders: per frame and agent, boxes in the agent's own frame plus the true pose."""

from freealign.datasets.demo import demo_path
from freealign.datasets.v2xsim import AgentFrame, Frame, agent_pairs, load_v2xsim

__all__ = ["AgentFrame", "Frame", "agent_pairs", "demo_path", "load_v2xsim"]
