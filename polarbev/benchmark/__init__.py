"""End-to-end benchmarks of PolarBEV: frames per second, stage times, throughput, training rate
(the ``polarbev bench`` command and the pytest-benchmark suite under ``bench/``)."""
