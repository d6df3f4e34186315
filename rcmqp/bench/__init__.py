"""Benchmarks: ``rcmqp bench`` (:mod:`rcmqp.bench.suite`) and ``rcmqp qp-export`` (:mod:`rcmqp.bench.qp_export`)."""

QP_FAMILIES = ("spiral_tight", "random", "four_level", "platform_clearance")
"""The problem families of ``rcmqp qp-export``, in the order they are written (here: the CLI lists them unimported)."""
