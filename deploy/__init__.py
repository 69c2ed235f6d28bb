"""How triseek is run: the ``triseek`` command (cli/), a run's launcher and its processes (run/,
nodes/), packet emulation (netem/), sweeps and studies (study/), benchmarks (bench/), and the
shipped scenarios, sweeps and configs (catalog.py names their folders)."""
