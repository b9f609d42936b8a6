"""The clock program: the chain occupancy program on (cell, time level), feedback u(x, t)."""
