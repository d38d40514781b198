"""``make bench``: how fast the networks run, for inference (:mod:`.inference`, on PyTorch and on ONNX
Runtime) and for training (:mod:`.training`); :mod:`.report` writes the tables, the figure and the runs."""

from mmx_bench.bench.inference import main, run_bench

__all__ = ["main", "run_bench"]
