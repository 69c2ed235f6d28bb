"""How triseek is run: the ``triseek`` command, shipped scenarios, (later) launcher and configs."""
