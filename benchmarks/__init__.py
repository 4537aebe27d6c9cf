"""Reusable benchmarks (each prints a table and appends card, command and date to
benchmarks/results/<name>.json) and the GPU-call scripts that run them (gpu_run.sh, the generic
one: stages named on its command line, each under its budget, QUICK=1 rehearses on the CPU).

A package (pyproject's package list) so that `from benchmarks.common import ...` needs no
sys.path edit: run them from the repository root with the package installed (`pip install -e .`)
or with PYTHONPATH=. (benchmarks/gpu_setup.sh sets it on the GPU machine).
"""
