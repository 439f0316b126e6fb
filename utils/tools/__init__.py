"""Tools: benchmarks, latency, the soak run, the report's experiments, shipping a model, the generalisation
benchmark."""
