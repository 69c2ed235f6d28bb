"""Packet-level emulation: network namespaces and the user-space link emulator between them."""
