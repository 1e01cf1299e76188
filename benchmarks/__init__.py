"""reflexnav benchmarks: ``python -m benchmarks [NAME ...] [--quick]``.

Each module ``bench_<name>.py`` has ``run(quick: bool) -> list[Row]``; every
figure is a median over repeated runs after warm-up, and every comparison is
a ratio measured in the same run. Results print as a table and are written
to ``benchmarks/results/<name>.json`` with the device they ran on.
"""
