"""The field process: answers the agents' sensor queries (the distributed runtime)."""
