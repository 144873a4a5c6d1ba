"""Follow the training config, and the ``run`` command's arguments, call by call.

Runs a tiny DQN training (``experiments.train``), a tiny PPO training, and a
tiny ``torchrl-fl run`` in this process under :func:`sys.setprofile`, and records
every call of a function of the package that receives the followed object (a
``TrainConfig`` or one of its sections, or the command's argument object) as an
argument. Prints for each scenario: the stops (such calls), the files they are
in, and the returns (a stop in a file that was visited before and left since).
Fewer files and fewer returns mean the parameter can be followed by reading
fewer places, each once. Each scenario is counted twice: every stop, and the
stops outside the config module itself (its constructor, checks, properties and
conversions are reading the config, not following it)::

    python benchmarks/trace_config.py            # this checkout
    PYTHONPATH=path/to/other python benchmarks/trace_config.py   # another one
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
from pathlib import Path


def _followed(value) -> bool:
    kind = type(value)
    module = kind.__module__ or ""
    if isinstance(value, argparse.Namespace):
        return True
    return module.startswith("torchrl_fl.experiments") and (
        kind.__name__.endswith(("Config", "Args", "Settings")))


def trace(fn) -> list[tuple[str, str]]:
    """The ``(file, function)`` stops of the package's calls that receive a followed object."""
    import torchrl_fl

    package = str(Path(torchrl_fl.__file__).parent)
    stops: list[tuple[str, str]] = []

    def profile(frame, event, arg):
        if event != "call":
            return
        code = frame.f_code
        if not code.co_filename.startswith(package):
            return
        count = code.co_argcount + code.co_kwonlyargcount
        names = code.co_varnames[:count]
        if any(_followed(frame.f_locals.get(n)) for n in names):
            stops.append((os.path.relpath(code.co_filename, package), code.co_qualname))

    sys.setprofile(profile)
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            fn()
    finally:
        sys.setprofile(None)
    return stops


def summary(stops: list[tuple[str, str]]) -> dict:
    """Stops, distinct files, and returns to a file already left."""
    files: list[str] = []
    returns = 0
    for file, _ in stops:
        if files and files[-1] == file:
            continue
        if file in files:
            returns += 1
        files.append(file)
    return {"stops": len(stops), "files": len(set(files)), "returns": returns,
            "functions": len(set(stops))}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--list", action="store_true", help="print every stop")
    args = parser.parse_args(argv)
    from torchrl_fl.experiments import TrainConfig, train
    from torchrl_fl.experiments.cli import main as cli

    with tempfile.TemporaryDirectory() as tmp:
        dqn = TrainConfig.from_dict({
            "preset": "minatar", "method": "dfa-onehot", "total_frames": 256,
            "init_random_frames": 64, "frames_per_batch": 32, "num_envs": 4,
            "log_every_frames": 128, "checkpoint_every_frames": 128, "output_dir": tmp})
        ppo = TrainConfig.from_preset(
            "ppo-minatar", method="dfa-onehot", total_frames=256, frames_per_batch=64,
            num_envs=4, log_every_frames=128, checkpoint_every_frames=128,
            output_dir=tmp)
        scenarios = {
            "train (DQN) config": lambda: train(dqn),
            "train (PPO) config": lambda: train(ppo),
            "run arguments": lambda: cli([
                "run", "--frames", "256", "--seeds", "0", "--test-seeds", "0",
                "--episodes", "1", "--max-steps", "50", "--jobs", "1",
                "--output-dir", str(Path(tmp) / "main"), "--no-progress"]),
        }
        out = {}
        for name, fn in scenarios.items():
            stops = trace(fn)
            out[name] = summary(stops)
            out[f"{name}, outside config.py"] = summary(
                [s for s in stops if s[0] != os.path.join("experiments", "config.py")])
            if args.list:
                print(f"# {name}")
                for file, function in stops:
                    print(f"  {file}:{function}")
    if args.json:
        print(json.dumps(out))
        return
    print(f"{'followed':<42}{'stops':>7}{'files':>7}{'returns':>9}{'functions':>11}")
    for name, row in out.items():
        print(f"{name:<42}{row['stops']:>7}{row['files']:>7}{row['returns']:>9}"
              f"{row['functions']:>11}")


if __name__ == "__main__":
    main()
