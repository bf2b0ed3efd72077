"""Figures (matplotlib): :mod:`freealign.plotting.scene` draws an aligned pair,
:mod:`freealign.plotting.fusion` a fused scene."""
