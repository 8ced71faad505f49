"""Benchmarks (not tests): ``drisf-bench solver | cues | node``, one module per subcommand."""
