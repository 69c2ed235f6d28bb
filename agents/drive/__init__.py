"""The drivers that carry out an agent's operations: wall clock, supersteps (in-process), lockstep."""
