"""The run's service processes besides the agents and the field service: the recorder, the router."""
