"""The training side of SMAT: what the stage scripts, evaluate.py and the benchmarks build on."""
