"""triseek's I/O modules: time (clocks), transports and the network layer, processes, traces,
reviews and plots. Everything that reads a clock, opens a socket, starts a thread or a process,
or writes a file lives here; the pure library is the rest of :mod:`common`."""
