"""The robot process and its step logic (the distributed runtime; see ARCHITECTURE.md)."""
