"""triseek's library: the paper's law, field models, formations, scenarios, the ideal system and
its theory, messages and keys, the fault models, the roster of roles, the Foxglove views.

Everything directly in this package is pure computation (no clock, no socket, no thread, no
global random state; the only I/O is reading a scenario file), so that the ideal simulator, the
in-process world and the distributed agents all call the same functions. What does I/O --
clocks, transports, the network layer, processes, traces, reviews, plots -- is in
:mod:`common.io`.
"""
