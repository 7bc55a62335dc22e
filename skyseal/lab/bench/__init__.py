"""The benchmarks behind ``skyseal bench``; every comparison is measured in the same run.

- :mod:`skyseal.lab.bench.crypto`: per-message CPU of envelope v1 per suite and
  payload, side by side with the suite's raw primitives and the earlier
  RSA+AES-CBC scheme (:mod:`skyseal.lab.bench._legacy`).
- :mod:`skyseal.lab.bench.transport`: latency, throughput and receiver cost of
  ``SecureNode`` vs plain Zenoh and Zenoh with mutual TLS, two processes (the
  responder is ``python -m skyseal.lab.bench.transport``).
- :mod:`skyseal.lab.bench.gateway`: Zenoh → gateway → ROS 2 latency and
  zero-loss rate vs a plain rclpy publisher, three processes (the PX4
  stand-in is ``python -m skyseal.lab.bench.gateway``).

Each module has ``run`` (returns the measurements), ``format_report`` or
``format_table`` (the human tables) and ``targets`` (the issues' targets,
evaluated on a run). None is imported here: each loads its own stack
(rclpy, Zenoh) when it is imported.
"""
