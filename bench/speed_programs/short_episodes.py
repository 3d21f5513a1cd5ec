"""Runs a training script as __main__ with every crossing episode cut at LENGTH steps.

    python short_episodes.py SCRIPT LENGTH [FLAG ...]

The script's own folder comes first on sys.path, so that a baseline copy imports its own envs.py.
"""

import os
import runpy
import sys

import gymnasium as gym


def main() -> None:
    script = os.path.abspath(sys.argv[1])
    sys.path.insert(0, os.path.dirname(script))
    import envs  # the script's own

    length, make_crossing = int(sys.argv[2]), envs.make_crossing
    envs.make_crossing = lambda *a, **k: gym.wrappers.TimeLimit(make_crossing(*a, **k), length)
    sys.argv = [script, *sys.argv[3:]]
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main()
