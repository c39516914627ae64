"""Benchmarks, run as ``aras bench ...``: they print figures, and no test times anything."""
