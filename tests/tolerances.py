"""Tolerances shared by the tests; loosen only with a reason written next to the change."""

ATOL = 1e-9
"""float64 geometry (poses, boxes, corners) on coordinates up to ~1 km."""
ATOL_FLOAT32_M = 1e-3
"""Graph attributes stored as float32: distances up to ~1 km carry ~6e-5 m of rounding."""
ATOL_FLOAT32_RAD = 1e-4
"""Graph angles stored as float32 (~2e-7 rad rounding, plus arctan2 on rounded inputs)."""
