"""The robot process and its step logic, and the drivers that run it in each world (docs/step-semantics.md)."""
