"""triseek's library: the paper's law, field models, scenarios, the ideal system and its theory.

Everything here is pure computation (no I/O beyond reading scenario files, no clock,
no global random state) so that the ideal simulator, the in-process world and the
distributed agents all call the same functions.
"""
