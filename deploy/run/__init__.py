"""How a run is made: the launcher, its child processes, who listens where, the lockstep coordinator."""
