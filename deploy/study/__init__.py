"""Studies of many runs: sweeps, their statistics, the bound checked against them, reports."""
