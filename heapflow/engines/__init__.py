"""Engines: what turns a scene into snapshots. ``pde`` (the transient model on py-pde) and ``automaton``."""
