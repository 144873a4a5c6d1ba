"""The games are an optional part: the library imports and works without their emulators.

Each check runs in a fresh interpreter. Where the emulators must be missing,
``sys.modules["ale_py"] = sys.modules["minatar"] = None`` is set first, so
that importing either fails as it does in an install without the game extras
(CI's library job has neither installed; this venv may have both).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[2]
BLOCK = 'import sys\nsys.modules["ale_py"] = None\nsys.modules["minatar"] = None\n'
GAME_MODULES = ("ale_py", "minatar", "torchrl_fl.games")

# Everything the library exposes, imported as a user of their own env would.
IMPORT_THE_LIBRARY = """
import json, sys
import torchrl_fl
import torchrl_fl.automata, torchrl_fl.automata.presets, torchrl_fl.constraint
import torchrl_fl.transforms, torchrl_fl.modules, torchrl_fl.objectives, torchrl_fl.capabilities
for name in torchrl_fl.__all__:
    getattr(torchrl_fl, name)
loaded = [m for m, module in sys.modules.items() if module is not None
          and (m.split(".")[0] in ("ale_py", "minatar") or m.startswith("torchrl_fl.games"))]
print(json.dumps(loaded))
"""

CARTPOLE = """
import json, sys
import torch
from torchrl.envs import GymEnv, TransformedEnv, Compose
from torchrl.modules import MLP, QValueActor
from torchrl_fl import Constraint, ConstraintEnforcer, ConstraintMonitor
from torchrl_fl.automata import presets

dither = Constraint.from_regex("no-dither", ".*(l r){2}", ["l", "r"])
runs = Constraint.from_preset("no-1d-overactuating", alphabet=["l", "r"])
env = TransformedEnv(GymEnv("CartPole-v1"),
                     Compose(ConstraintMonitor(dither, write_tally=True), ConstraintMonitor(runs)))
env.set_seed(0)
torch.manual_seed(0)
key = lambda c: ("next", *c.violation_key)
random = env.rollout(300, break_when_any_done=False)
actor = QValueActor(MLP(out_features=2, num_cells=[16]), in_keys=["observation"],
                    spec=env.action_spec)
enforced = env.rollout(300, ConstraintEnforcer(actor, [dither, runs]), break_when_any_done=False)
print(json.dumps({
    "random": [int(random[key(c)].sum()) for c in (dither, runs)],
    "enforced": [int(enforced[key(c)].sum()) for c in (dither, runs)],
    "names": list(presets.names()),
    "emulators": [m for m in ("ale_py", "minatar") if sys.modules.get(m) is not None],
}))
"""

MISSING = """
import json
from torchrl_fl import TorchrlFLError
from torchrl_fl.automata import presets
from torchrl_fl.games import register_envs_for
from torchrl_fl.experiments.envs import make_env

calls = {
    "register ALE": lambda: register_envs_for("ALE/Breakout-v5"),
    "register MinAtar": lambda: register_envs_for("MinAtar/Breakout-v1"),
    "alphabet of another ALE game": lambda: presets.alphabet_for("ALE/Pong-v5"),
    "make_env MinAtar": lambda: make_env("MinAtar/Breakout-v1", []),
}
out = {}
for what, call in calls.items():
    try:
        call()
    except TorchrlFLError as error:
        out[what] = [type(error).__name__, str(error)]
    else:
        out[what] = None
# The paper's games' alphabets are data: their constraints build without an emulator.
presets.build("no-1d-dithering", presets.alphabet_for("ALE/Breakout-v5"))
out["alphabet of ALE Breakout"] = list(presets.alphabet_for("ALE/Breakout-v5").symbols)
print(json.dumps(out))
"""


def _run(code: str, *, blocked: bool):
    proc = subprocess.run([sys.executable, "-c", (BLOCK if blocked else "") + code],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_importing_the_library_imports_no_game_content():
    # Not blocked: whatever is installed, the library's own imports reach none of it.
    assert _run(IMPORT_THE_LIBRARY, blocked=False) == []


def test_the_library_imports_with_the_emulators_unimportable():
    assert _run(IMPORT_THE_LIBRARY, blocked=True) == []


def test_constraints_on_cartpole_monitor_and_enforce_without_emulators():
    report = _run(CARTPOLE, blocked=True)
    assert report["emulators"] == []
    assert "no-1d-dithering" in report["names"]
    assert min(report["random"]) > 0  # 300 random pushes dither and run
    assert report["enforced"] == [0, 0]  # the enforcer never lets them


def test_reaching_a_game_without_its_emulator_names_the_package_and_the_extra():
    report = _run(MISSING, blocked=True)
    for what, package, extra in (
        ("register ALE", "ale-py", "atari"),
        ("register MinAtar", "minatar", "minatar"),
        ("alphabet of another ALE game", "ale-py", "atari"),
        ("make_env MinAtar", "minatar", "minatar"),
    ):
        assert report[what] is not None, what
        name, message = report[what]
        assert name == "EmulatorMissingError", (what, name)
        assert f"'{package}'" in message and f"pip install 'torchrl_fl[{extra}]'" in message
    assert report["alphabet of ALE Breakout"] == ["n", "f", "r", "l"]


def test_the_emulators_are_extras_not_dependencies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = [d.split(">")[0].split("=")[0].split("<")[0] for d in project["dependencies"]]
    assert "ale-py" not in names and "minatar" not in names
    assert any(d.startswith("minatar") for d in project["optional-dependencies"]["minatar"])
    assert any(d.startswith("ale-py") for d in project["optional-dependencies"]["atari"])


@pytest.mark.parametrize("module", ["torchrl_fl.games", "torchrl_fl.games.envs",
                                    "torchrl_fl.games.labelings"])
def test_the_games_data_imports_no_emulator_and_no_torch(module):
    code = f"import json, sys\nimport {module}\n" + (
        'print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] '
        'in ("ale_py", "minatar", "torch"))))\n')
    assert _run(code, blocked=False) == []
