from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib.metadata
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import torchrl_fl
from torchrl_fl.automata import presets
from torchrl_fl.experiments import cli, files, flags
from torchrl_fl.experiments.cli import progress
from torchrl_fl.experiments.cli import run as run_command
from torchrl_fl.experiments.cli import train as train_command
from torchrl_fl.experiments.config import METHODS, PRESETS, SECTIONS, TrainConfig
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.experiments.results import read_results

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Tiny budgets: learning starts after 64 random frames, a few hundred frames in all.
TINY = ["--num-envs", "1", "--frames-per-batch", "16", "--init-random-frames", "64",
        "--batch-size", "16", "--log", "none", "--log-every-frames", "64",
        "--checkpoint-every-frames", "10000", "--no-progress"]

#: A ``python -c`` program that runs the CLI in a fresh process.
MAIN = "import sys; from torchrl_fl.experiments.cli import main; sys.exit(main())"


pytestmark = pytest.mark.usefixtures("restore_cli_state")


def run_main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


BAD = [
    (["constraints", "describe", "no-such-constraint"], "no-such-constraint"),
    (["constraints", "describe", "no-1d-dithering", "--game", "Nope/Game-v0"], "Nope/Game-v0"),
    (["constraints", "describe", "no-2d-dithering", "--game", "ALE/Breakout-v5"],
     "no-2d-dithering"),
    (["constraints", "frobnicate"], "frobnicate"),
    (["train", "--method", "dfa-twohot"], "dfa-twohot"),
    (["train", "--preset", "laptop"], "laptop"),
    (["train", "--game", "Nope/Game-v0"], "Nope/Game-v0"),
    (["train", "--constraints", "no-wiggling"], "no-wiggling"),
    (["train", "--constraints", "no-2d-dithering"], "no-2d-dithering"),
    (["train", "--game", "MinAtar/Breakout-v1", "--constraints", "no-1d-dithering",
      "no-2d-overactuating"], "no-2d-overactuating"),
    (["train", "--total-frames", "ten"], "ten"),
    (["train", "--total-frames", "0"], "--total-frames 0 must be an int >= 1"),
    (["run", "--frames", "-5"], "--frames -5 must be an int >= 1"),
    (["train", "--loss", "hinge"], "hinge"),
    (["run", "--methods", "baseline", "dfa-twohot"], "dfa-twohot"),
    (["run", "--game", "Nope/Game-v0"], "Nope/Game-v0"),
    (["run", "--constraints", "no-2d-dithering"], "no-2d-dithering"),
    (["run", "--preset", "laptop"], "laptop"),
    (["run", "--set", "no_such_field=1"], "no_such_field"),
    (["run", "--set", "lr"], "lr"),
    (["evaluate", "/nonexistent/run-folder"], "/nonexistent/run-folder"),
    (["plot", "/nonexistent/results.json"], "/nonexistent/results.json"),
    ([], "COMMAND"),
    # a game whose observations do not fit its network, checked before anything is built
    (["train", "--game", "Breakout"], ("--game Breakout ", "NAME-vN", "ALE/Breakout-v5")),
    (["train", "--game", "Breakout-v4"], ("--game Breakout-v4 ", "(210, 160, 3)", "[10, 10, C]")),
    (["run", "--game", "Breakout-v4"], ("--game Breakout-v4 ", "[10, 10, C]")),
    (["train", "--constraints", "no-1d-dithering", "no-1d-dithering"],
     "'no-1d-dithering' more than once"),
    (["run", "--constraints", "no-1d-dithering", "no-1d-dithering"], "more than once"),
    # devices, before config.json is written
    (["train", "--device", "foo"], ("--device foo ", "'cuda:N'")),
    (["train", "--device", "meta"], ("--device meta ", "'cpu'")),
    (["train", "--device", "cuda:99"], ("--device cuda:99 ", "not available")),
    (["run", "--device", "cuda:99"], ("--device cuda:99 ", "not available")),
    (["evaluate", "/nonexistent/run-folder", "--device", "meta"], "/nonexistent/run-folder"),
    # values that parse but make no sense
    (["train", "--lr", "inf"], ("--lr inf ", "finite number > 0")),
    (["train", "--penalty", "inf"], ("--penalty inf ", "<= 0")),
    (["train", "--penalty", "-inf"], ("--penalty -inf ", "<= 0")),
    (["train", "--max-grad-norm", "inf"], ("--max-grad-norm inf ", "> 0")),
    (["train", "--batch-size", "100000000"], ("batch_size=100000000", "buffer_size=100000")),
    (["train", "--seed", str(2**64)], (f"--seed {2**64} ", "[0, 2147483647]")),
    (["run", "--seeds", "0", str(2**40)], (f"--seeds {2**40} ", "[0, 2147483647]")),
    (["run", "--set", "lr=inf"], "--set lr=inf "),
    (["run", "--jobs", "0"], ("--jobs", "got 0", ">= 1")),
    (["run", "--seeds", "0", "0"], ("--seeds repeats 0", "distinct")),
    (["run", "--methods", "baseline", "baseline"], ("--methods repeats baseline", "distinct")),
    # the evaluation settings of run are checked before anything is trained
    (["run", "--episodes", "0"], "--episodes 0 must be a positive int"),
    (["run", "--max-steps", "0"], "--max-steps 0 must be a positive int"),
    (["run", "--test-seeds", "3", "3"], ("--test-seeds 3 3 repeats", "distinct")),
    (["run", "--test-seeds", "-1"], ("--test-seeds -1: a test seed", "[0, 2147483647]")),
    # one source for each option of run
    (["run", "--frames", "200", "--set", "total_frames=300"],
     ("--frames 200", "--set total_frames=300", "give one")),
    (["run", "--game", "MinAtar/Seaquest-v1", "--set", "game=MinAtar/Breakout-v1"],
     ("--game MinAtar/Seaquest-v1", "game='MinAtar/Breakout-v1'", "give one")),
    (["run", "--set", "seed=3"], ("'seed'", "--seeds")),
    (["run", "--set", "method=baseline"], ("'method'", "--methods")),
    (["run", "--set", "run_name=mine"], ("'run_name'", "folder")),
    (["evaluate", "/nonexistent/run-folder", "--test-seeds", "0", "0"],
     "/nonexistent/run-folder"),
]


@pytest.mark.parametrize("argv,bad", BAD, ids=[" ".join(a) or "(none)" for a, _ in BAD])
def test_bad_arguments_exit_2_with_one_line(capsys, tmp_path, argv, bad):
    rc, out, err = run_main(capsys, *argv, *(["--output-dir", tmp_path] if argv[:1] in
                                              (["train"], ["run"]) else []))
    assert rc == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("torchrl-fl") and "error" in lines[0]
    for word in (bad,) if isinstance(bad, str) else bad:
        assert word in lines[0]
    assert "Traceback" not in err
    assert not list(tmp_path.iterdir())  # nothing was trained or written


def test_negative_numbers_are_values():
    ns = cli.build_parser().parse_args(["train", "--penalty", "-1e3", "--eps-end", "0"])
    assert ns.make(ns).overrides == {"penalty": -1000.0, "eps_end": 0.0}
    ns = cli.build_parser().parse_args(["train", "--penalty", "-.5"])
    assert ns.make(ns).overrides == {"penalty": -0.5}
    with pytest.raises(cli.UsageError, match="--penalty: expected one argument"):
        cli.build_parser().parse_args(["train", "--penalty", "-x"])  # -x is still an option


def test_version(capsys):
    rc, out, err = run_main(capsys, "--version")
    assert rc == 0 and err == ""
    assert out == f"torchrl-fl {importlib.metadata.version('torchrl_fl')}\n"
    assert torchrl_fl.__version__ == importlib.metadata.version("torchrl_fl")


def test_run_set_sets_the_options_with_flags(tmp_path):
    ns = cli.build_parser().parse_args([
        "run", "--set", "total_frames=300", "--set", "game=MinAtar/Seaquest-v1",
        "--set", "constraints=no-1d-dithering", "--set", f"output_dir={tmp_path}",
        "--set", "lr=1e-4"])
    args = ns.make(ns)
    assert (args.frames, args.game, args.constraints, args.output_dir) == (
        300, "MinAtar/Seaquest-v1", ("no-1d-dithering",), str(tmp_path))
    assert args.overrides == {"lr": 1e-4}
    configs = run_command.run_configs(args)
    assert {(c.total_frames, c.game, c.lr, c.output.output_dir) for c in configs} == {
        (300, "MinAtar/Seaquest-v1", 1e-4, str(tmp_path))}
    assert not list(tmp_path.iterdir())
    # flags alone still give the defaults of RunArgs
    ns = cli.build_parser().parse_args(["run"])
    assert ns.make(ns) == cli.RunArgs()
    # the Python API has one place for each option too
    with pytest.raises(cli.UsageError, match="'game'.*RunArgs.game"):
        run_command.cmd_run(cli.RunArgs(overrides={"game": "MinAtar/Seaquest-v1"},
                                output_dir=str(tmp_path)))
    assert not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("trained")
    assert cli.main(["-q", "train", "--total-frames", "64", "--output-dir", str(out),
                     *TINY]) == 0
    return out / "MinAtar-Breakout-v1__baseline__no-1d-dithering__s0"


def _destinations(tmp_path):
    """Bad output paths (the folder and file they need are made here)."""
    (tmp_path / "a-folder").mkdir()
    (tmp_path / "a-file").write_text("kept\n")
    return {"a folder": (tmp_path / "a-folder", "is a folder"),
            "under a file": (tmp_path / "a-file" / "out.json", "which is a file"),
            "empty": ("", "is empty")}


def _tree(root):
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None
            for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("case", ["a folder", "under a file", "empty"])
@pytest.mark.parametrize("command", ["evaluate -o", "evaluate --plot", "plot -o",
                                     "describe --dot", "describe --png"])
def test_bad_destinations_are_refused_before_any_work(capsys, tmp_path, trained_run, command,
                                                      case):
    dest, words = _destinations(tmp_path)[case]
    results = tmp_path / "results.json"
    results.write_text("{}")
    argv = {
        "evaluate -o": ["evaluate", trained_run, "-o", dest],
        "evaluate --plot": ["evaluate", trained_run, "-o", tmp_path / "r.json", "--plot", dest],
        "plot -o": ["plot", results, "-o", dest],
        "describe --dot": ["constraints", "describe", "no-1d-dithering", "--dot", dest],
        "describe --png": ["constraints", "describe", "no-1d-dithering", "--png", dest],
    }[command]
    before, run_before = _tree(tmp_path), _tree(trained_run)
    start = time.perf_counter()
    rc, out, err = run_main(capsys, "-q", *argv)
    assert rc == 2 and out == ""
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("torchrl-fl: error: ") and words in err
    assert str(dest) in err
    assert _tree(tmp_path) == before and _tree(trained_run) == run_before  # nothing lost
    assert time.perf_counter() - start < 20  # refused before evaluating


def test_evaluate_keeps_old_results_when_a_csv_cannot_be_written(capsys, tmp_path, trained_run):
    (tmp_path / "results.json").write_text("old results\n")
    (tmp_path / "results.csv").mkdir()  # where the summary CSV goes
    rc, out, err = run_main(capsys, "evaluate", trained_run, "-o", tmp_path / "results.json")
    assert rc == 2 and out == "" and len(err.splitlines()) == 1
    assert "results.csv' is a folder" in err
    assert (tmp_path / "results.json").read_text() == "old results\n"


@pytest.mark.parametrize("argv,words", [
    (["plot", "{d}/r.json", "-o", "{d}/r.json"], "'{d}/r.json' is also the input"),
    (["evaluate", "{run}", "-o", "{d}/x.csv"], "summary CSV '{d}/x.csv' is also -o/--output"),
    (["evaluate", "{run}", "-o", "{d}/x.json", "--plot", "{d}/x_episodes.csv"],
     "--plot '{d}/x_episodes.csv' is also the episodes CSV"),
])
def test_outputs_that_overwrite_each_other_are_refused(capsys, tmp_path, trained_run, argv,
                                                       words):
    (tmp_path / "r.json").write_text("{}")
    fill = {"d": tmp_path, "run": trained_run}
    before = _tree(tmp_path)
    rc, out, err = run_main(capsys, *(a.format(**fill) for a in argv))
    assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
    assert words.format(**fill) in err and "Traceback" not in err
    assert _tree(tmp_path) == before


def test_read_only_destination(capsys, tmp_path, trained_run, monkeypatch):
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    real = files.tempfile.mkstemp

    def mkstemp(*args, dir=None, **kwargs):  # root writes anywhere: refuse as the kernel would
        if folder in (Path(dir), *Path(dir).parents):
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(files.tempfile, "mkstemp", mkstemp)
    try:
        rc, _, err = run_main(capsys, "evaluate", trained_run, "-o", folder / "results.json")
        assert rc == 2 and len(err.splitlines()) == 1
        assert f"{str(folder)!r} is not writable" in err
        rc, _, err = run_main(capsys, "train", "--output-dir", folder / "runs",
                              "--total-frames", 64, *TINY)
        assert rc == 2 and len(err.splitlines()) == 1 and "is not writable" in err
        folder.chmod(0o755)
        (folder / "results.json").write_text("old\n")  # a file that is there, in that folder
        folder.chmod(0o555)
        rc, _, err = run_main(capsys, "evaluate", trained_run, "-o", folder / "results.json")
        assert rc == 2 and f"{str(folder)!r} is not writable" in err
    finally:
        folder.chmod(0o755)
    assert [p.name for p in folder.iterdir()] == ["results.json"]
    assert (folder / "results.json").read_text() == "old\n"


@pytest.mark.parametrize("command", ["train", "run"])
def test_output_dir_that_is_a_file(capsys, tmp_path, command):
    afile = tmp_path / "a-file"
    afile.write_text("kept\n")
    for dest, words in ((afile, "is a file"), (afile / "runs", "which is a file")):
        rc, out, err = run_main(capsys, command, "--output-dir", dest, "--frames" if
                                command == "run" else "--total-frames", 64)
        assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
        assert words in err and str(dest) in err and "Traceback" not in err
    assert afile.read_text() == "kept\n" and [p.name for p in tmp_path.iterdir()] == ["a-file"]


def test_last_frames_reads_only_whole_rows(tmp_path):
    path = tmp_path / "metrics.csv"
    assert progress.last_frames(path) == 0
    path.write_text("frames,updates\n")
    assert progress.last_frames(path) == 0
    path.write_text("frames,updates\n64,0\n128,16\n19")  # a row being written
    assert progress.last_frames(path) == 128


def test_training_progress_sums_the_runs_frames(tmp_path):
    from torchrl_fl.experiments.config import TrainConfig

    configs = [TrainConfig(seed=s, total_frames=96, frames_per_batch=8, output_dir=str(tmp_path))
               for s in (0, 1)]
    bar = progress.TrainingProgress(configs)
    try:
        assert bar.bar.total == 192 and bar.frames() == 0
        (tmp_path / configs[0].name).mkdir()
        (tmp_path / configs[0].name / "metrics.csv").write_text("frames\n64\n128\n")
        assert bar.frames() == 96  # a run counts up to its own total
    finally:
        bar.bar.close()


def test_the_command_line_imports_no_torch_matplotlib_tqdm_or_ray():
    """``torchrl-fl --help`` and a bad argument stay quick: the heavy imports wait for use."""
    program = ("import sys, torchrl_fl.experiments.cli, torchrl_fl.experiments.results; "
               "print(sorted({'torch', 'matplotlib', 'tqdm', 'ray'} & set(sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True,
                          timeout=120, cwd=os.getcwd())
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_gymnasium_warnings_are_one_plain_line():
    proc = subprocess.run(
        [sys.executable, "-c", MAIN,
         "constraints", "describe", "no-1d-dithering", "--game", "Breakout"],
        capture_output=True, text=True, timeout=120, cwd=os.getcwd())
    assert proc.returncode == 0, proc.stderr
    assert "\x1b" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchrl-fl: warning: UserWarning: "), lines
    assert "`Breakout-v4`" in lines[0]


def test_bad_argument_through_the_entry_point():
    # The real process: also no ALE banner or TorchRL log lines on stderr.
    proc = subprocess.run(
        [sys.executable, "-c", MAIN,
         "constraints", "describe", "no-2d-dithering", "--game", "ALE/Breakout-v5"],
        capture_output=True, text=True, timeout=120, cwd=os.getcwd())
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "no-2d-dithering" in proc.stderr and "ALE/Breakout-v5" in proc.stderr


def test_help_exits_0(capsys):
    rc, out, _ = run_main(capsys, "train", "--help")
    assert rc == 0
    # every TrainConfig field is a flag, with its docstring as help
    assert "--total-frames" in out and "Agent steps to train for" in out
    assert "--enforce-train" in out and "--no-enforce-train" in out


def _subparser(parser, *words):
    for word in words:
        (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        parser = sub.choices[word]
    return parser


def _squashed(text):
    return "".join(text.replace("``", "").split())


def _setting_docs() -> dict[str, str]:
    """The docstring of every TrainConfig setting by its flat name (sections' fields too)."""
    docs = {k: v for k, v in flags.field_docs(TrainConfig).items() if k not in SECTIONS}
    for section in SECTIONS.values():
        docs.update(flags.field_docs(section))
    return docs


def test_each_train_config_field_is_one_flag_with_its_doc_as_help():
    train = _subparser(cli.build_parser(), "train")
    docs = _setting_docs()
    actions = {}
    for action in train._actions:
        actions.setdefault(action.dest, []).append(action)
    names = list(TrainConfig.setting_names())
    assert {d for d in actions if d.startswith("overrides.")} == {
        f"overrides.{name}" for name in names if name != "preset"}
    assert [a.option_strings for a in actions["preset"]] == [["--preset"]]  # train's own
    for name in names:
        assert docs.get(name), f"TrainConfig.{name} has no docstring"
        if name == "preset":
            continue
        (action,) = actions[f"overrides.{name}"]
        flag = "--" + name.replace("_", "-")
        assert action.option_strings in ([flag], [flag, "--no-" + flag[2:]])
        assert action.help.replace("%%", "%").startswith(docs[name].replace("``", ""))


def test_train_help_lists_the_field_docs(capsys):
    rc, out, _ = run_main(capsys, "train", "--help")
    assert rc == 0
    docs = {**flags.field_docs(TrainConfig), **_setting_docs()}
    for name, doc in docs.items():
        if name != "preset":  # --preset is train's own (TrainArgs.preset)
            assert _squashed(doc) in _squashed(out)
    assert _squashed(flags.field_docs(cli.TrainArgs)["preset"]) in _squashed(out)
    # values that differ between presets are shown per preset
    shown = ", ".join(f"{TrainConfig.from_preset(p).total_frames} ({p})" for p in PRESETS)
    assert len(PRESETS) > 1 and _squashed(f"(default: {shown})") in _squashed(out)


@dataclasses.dataclass(frozen=True)
class _WarmupConfig(TrainConfig):
    warmup_frames: int = 7
    """Agent steps of learning-rate warm-up."""


@dataclasses.dataclass
class _WarmupTrainArgs(cli.TrainArgs):
    overrides: dict = flags.option(default_factory=dict, fields_of=_WarmupConfig,
                                     skip=("preset",))
    """Fields of the config with a warm-up."""


def test_a_new_config_field_is_a_flag_with_no_other_edit(capsys, monkeypatch):
    monkeypatch.setitem(cli.COMMANDS, ("train",),
                        cli.Command(_WarmupTrainArgs, train_command.cmd_train))
    rc, out, _ = run_main(capsys, "train", "--help")
    assert rc == 0 and "Agent steps of learning-rate warm-up. (default: 7)" in " ".join(
        out.split())
    ns = cli.build_parser().parse_args(["train", "--warmup-frames", "3", "--lr", "0.1"])
    assert ns.make(ns).overrides == {"warmup_frames": 3, "lr": 0.1}


def test_each_command_is_its_dataclass_and_call():
    parser = cli.build_parser()
    for words, command in cli.COMMANDS.items():
        sub = _subparser(parser, *words)
        assert sub.get_default("func") is command.run
        flags = {a.dest for a in sub._actions if a.dest != "help"}
        fields = {f.name for f in dataclasses.fields(command.args)}
        assert {d.split(".")[0] for d in flags} == fields  # no option outside the dataclass


def test_constraints_list(capsys):
    rc, out, _ = run_main(capsys, "constraints", "list")
    assert rc == 0
    paper, state = out.split("\n\nState-conditioned")
    lines = paper.splitlines()
    assert [line.split()[0] for line in lines] == list(presets.names())
    for line, name in zip(lines, presets.names(), strict=True):
        assert presets.describe(name) in line
    lines = state.splitlines()[1:]  # after the heading, one line per state-conditioned preset
    assert [line.split()[0] for line in lines] == list(presets.state_conditioned_names())
    for line, name in zip(lines, presets.state_conditioned_names(), strict=True):
        game, pattern, why = presets.state_conditioned(name)
        assert pattern in line and why in line


@pytest.mark.parametrize("name,game", [("no-1d-dithering", "ALE/Breakout-v5"),
                                       ("no-2d-dithering", "MinAtar/Seaquest-v1")])
def test_constraints_describe_matches_the_compiled_preset(capsys, tmp_path, name, game):
    dot, png = tmp_path / "dfa.dot", tmp_path / "dfa.png"
    rc, out, _ = run_main(capsys, "constraints", "describe", name, "--game", game,
                          "--dot", dot, "--png", png)
    assert rc == 0
    dfa = presets.build(name, presets.alphabet_for(game))
    fields = dict(line.split(": ", 1) for line in out.splitlines() if ": " in line)
    assert int(fields["states"]) == dfa.num_states
    assert fields["accepting (violation) states"] == str(sorted(dfa.accepting))
    assert fields["dead-end states"] == str(sorted(dfa.dead_ends()))
    word = dfa.shortest_violating_word()
    assert fields["shortest violating word"] == " ".join(word)
    assert dfa.accepts(fields["shortest violating word"].split())
    assert dot.read_text() == dfa.to_dot() + "\n"
    assert png.read_bytes().startswith(PNG_MAGIC)


def test_constraints_describe_breakout_dithering_values(capsys):
    rc, out, _ = run_main(capsys, "constraints", "describe", "no-1d-dithering", "--game",
                          "ALE/Breakout-v5")
    assert rc == 0
    assert "states: 5" in out.splitlines()
    assert "shortest violating word: l r l r" in out.splitlines()
    assert "actions: 0:NOOP=n, 1:FIRE=f, 2:RIGHT=r, 3:LEFT=l" in out.splitlines()


def metrics_rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("method", [m for m in METHODS if "dqn" in get_method(m).algos])
def test_train_then_evaluate_each_method(capsys, tmp_path, method):
    rc, out, err = run_main(capsys, "-q", "train", "--method", method, "--total-frames", 256,
                            "--output-dir", tmp_path / "runs", *TINY)
    assert rc == 0, err
    run_dir = tmp_path / "runs" / f"MinAtar-Breakout-v1__{method}__no-1d-dithering__s0"
    assert out.strip() == f"run: {run_dir}"
    final = torch.load(run_dir / "final.pt", weights_only=True)
    assert final["frames"] == 256 and final["config"]["method"] == method
    results = tmp_path / "res" / "results.json"
    rc, out, err = run_main(capsys, "-q", "evaluate", run_dir, "--episodes", 1,
                            "--test-seeds", 0, "--max-steps", 200, "-o", results,
                            "--plot", tmp_path / "res" / "plot.png")
    assert rc == 0, err
    res = read_results(results)
    assert [(e.method, e.enforcer, e.test_seed) for e in res.episodes] == [
        (method, False, 0), (method, True, 0)]
    assert res.runs[0]["config"]["method"] == method
    assert res.protocol["shaping"] is False and res.protocol["reset"] == "partial"
    on = [e for e in res.episodes if e.enforcer][0]
    assert on.violations == {"no-1d-dithering": 0}
    assert all(e.reward >= 0 for e in res.episodes)  # raw MinAtar reward, never a penalty
    assert (tmp_path / "res" / "results.csv").exists()
    assert (tmp_path / "res" / "plot.png").read_bytes().startswith(PNG_MAGIC)
    table = out.splitlines()
    assert table[0].split()[:3] == ["game", "method", "enforcer"]
    assert [line.split()[1:3] for line in table[1:3]] == [[method, "off"], [method, "on"]]


def test_train_resumes_from_checkpoint(capsys, tmp_path):
    common = ["-q", "train", "--method", "dfa-onehot", "--output-dir", tmp_path, *TINY]
    assert run_main(capsys, *common, "--total-frames", 192)[0] == 0
    run_dir = tmp_path / "MinAtar-Breakout-v1__dfa-onehot__no-1d-dithering__s0"
    first = metrics_rows(run_dir)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["frames"] == 192
    assert run_main(capsys, *common, "--total-frames", 384)[0] == 0
    second = metrics_rows(run_dir)
    # Resumed: the first run's rows (with their timings) are kept, the new ones follow.
    assert second[: len(first)] == first
    assert [int(r["frames"]) for r in second[len(first):]][-1] == 384
    final = torch.load(run_dir / "final.pt", weights_only=True)
    assert final["frames"] == 384
    assert final["updates"] > ckpt["updates"]
    # --no-resume starts over: the rows are rewritten.
    assert run_main(capsys, *common, "--total-frames", 192, "--no-resume")[0] == 0
    assert metrics_rows(run_dir) != first


def test_run_smoke(capsys, tmp_path):
    out_dir = tmp_path / "main"
    rc, out, err = run_main(capsys, "-q", "run", "--frames", 192, "--seeds", 0, 1,
                            "--episodes", 1, "--test-seeds", 0, "--max-steps", 200,
                            "--jobs", 2, "--no-progress", "--output-dir", out_dir,
                            "--set", "num_envs=1", "--set", "frames_per_batch=16",
                            "--set", "init_random_frames=64", "--set", "batch_size=16",
                            "--set", "log='none'")
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["game", "method", "enforcer"]
    rows = [line.split()[1:4] for line in lines[1:5]]
    assert rows == [["baseline", "off", "2"], ["baseline", "on", "2"],
                    ["dfa-onehot", "off", "2"], ["dfa-onehot", "on", "2"]]
    res = json.loads((out_dir / "results.json").read_text())
    assert len(res["runs"]) == 4 and len(res["episodes"]) == 8
    assert {r["config"]["total_frames"] for r in res["runs"]} == {192}
    assert (out_dir / "results.png").read_bytes().startswith(PNG_MAGIC)
    assert (out_dir / "results.csv").exists()


@pytest.mark.parametrize("flags,mode", [([], "both"), (["--enforcer"], "on"),
                                        (["--enforcer", "off"], "off"),
                                        (["--no-enforcer"], "off")])
def test_evaluate_enforcer_flags(flags, mode):
    ns = cli.build_parser().parse_args(["evaluate", "some/run", *flags])
    args = ns.make(ns)
    assert args.enforcer == mode and args.run_dirs == ["some/run"]
    assert train_command.ENFORCER_MODES[mode] == {"both": (False, True), "on": (True,),
                                         "off": (False,)}[mode]


def test_run_defaults_are_the_main_job():
    ns = cli.build_parser().parse_args(["run"])
    args = ns.make(ns)
    assert (args.game, args.constraints, args.methods) == (
        "MinAtar/Breakout-v1", ("no-1d-dithering",), ("baseline", "dfa-onehot"))
    assert args.device == "cpu" and args.preset == "minatar"
    assert len(args.seeds) >= 2  # a confidence interval needs two training seeds


def test_run_shows_one_bar_over_all_agents_and_few_lines(capsys, tmp_path):
    # Default logging (INFO) and the progress bar on, as the main job runs.
    rc, out, err = run_main(capsys, "run", "--frames", 128, "--seeds", 0, "--episodes", 1,
                            "--test-seeds", 0, 1, "--max-steps", 50, "--jobs", 1,
                            "--output-dir", tmp_path, "--set", "num_envs=1",
                            "--set", "frames_per_batch=16", "--set", "init_random_frames=32",
                            "--set", "batch_size=16", "--set", "log='none'",
                            "--set", "log_every_frames=32")
    assert rc == 0, err
    updates = err.replace("\r", "\n").splitlines()
    training = [u for u in updates if u.startswith("training 2 agents:")]
    assert training and "256/256" in training[-1]  # frames of both agents, one bar
    assert "<" in training[-1]  # elapsed<remaining: the time estimate
    evaluation = [u for u in updates if u.startswith("evaluating 2 agents:")]
    assert evaluation and "8/8" in evaluation[-1]  # 2 agents x 2 enforcer x 2 seeds x 1
    assert not [u for u in updates if " INFO " in u]  # no log line per metrics row
    assert [line.split()[1:3] for line in out.splitlines()[1:5]] == [
        ["baseline", "off"], ["baseline", "on"], ["dfa-onehot", "off"], ["dfa-onehot", "on"]]
    # one agent per method: no interval, said as such
    assert "nan" not in out and all("(n=1)" in line for line in out.splitlines()[1:5])
