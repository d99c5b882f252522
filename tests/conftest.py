"""Test-wide settings. Single-threaded BLAS before numpy loads: the products here are small, and on a
shared 2-core machine OpenBLAS threads made them 10-30x slower (see bench/perf.py); users can still
override it in the environment."""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
