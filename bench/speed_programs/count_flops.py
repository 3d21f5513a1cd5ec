"""Runs a training script as __main__ under torch's FLOP counter and writes the matmul FLOPs of
the whole run, and each matmul call's op, shapes, strides and count, to OUT as JSON.

    python count_flops.py SCRIPT OUT [FLAG ...]

The script's own folder comes first on sys.path, so that a baseline copy imports its own envs.py.
"""

import json
import os
import runpy
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

MATMULS = ("mm", "addmm", "bmm", "baddbmm")


class MatmulShapes(TorchDispatchMode):
    """Counts each matmul call by its op and its tensor arguments' shapes and strides."""

    def __init__(self):
        super().__init__()
        self.counts = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in MATMULS:
            tensors = [
                [list(a.shape), list(a.stride())] for a in args if isinstance(a, torch.Tensor)
            ]
            key = json.dumps([name, tensors])
            self.counts[key] = self.counts.get(key, 0) + 1
        return func(*args, **(kwargs or {}))


def main() -> None:
    script = os.path.abspath(sys.argv[1])
    sys.path.insert(0, os.path.dirname(script))
    out, sys.argv = sys.argv[2], [script, *sys.argv[3:]]
    with FlopCounterMode(display=False) as counter, MatmulShapes() as shapes:
        runpy.run_path(script, run_name="__main__")
    matmuls = [[*json.loads(key), count] for key, count in shapes.counts.items()]
    with open(out, "w") as f:
        json.dump({"flops": counter.get_total_flops(), "matmuls": matmuls}, f)


if __name__ == "__main__":
    main()
