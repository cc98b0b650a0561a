"""The runtime that composes channel and stations: scenario loading, node, clocks, processes, watchdog, recorder, MCAP log, station registry."""
