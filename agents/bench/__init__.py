"""The agents' benchmarks (``swarm bench latency|scale|soak``): figures printed, never asserted."""
