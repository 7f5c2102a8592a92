"""Copy a finished run's final policy into ``models/`` as ``{task}_{method}_{NvM}.zip`` (its last stage's scenario).

A policy of the opponents' side adds its side (``predator-prey_cpf-rgr_5v2_prey.zip``) and ``--tag`` a last part
that says how it was trained (``--tag self-play``: ``predator-prey_cpf-rgr_5v2_self-play.zip``).

    python models/export.py runs/paper_presets/TRIAL                          # a study trial's final policy
    python models/export.py runs/paper_presets/TRIAL/stages/stage1_5v2.zip    # a curriculum's first stage
    python models/export.py runs/my_run --set nearest_opponents=2
    python models/export.py runs/self_play/phases/g3_prey --tag self-play

A model archive instead of a run folder exports that archive: a curriculum keeps every stage's model under
``stages/``, so its first stage (the default run where the curriculum starts with it) ships beside its final one.

``--set`` changes a locality setting saved with the policy (``nearest_allies``, ``nearest_opponents``,
``comm_range``): these hold no weights, so the file plays as if it had been trained with the new value wherever the
two agree (e.g. at 5v2, ``nearest_opponents`` 2 and 3 both select every opponent). The archive keeps the run's
trainer state (task, scenario, arguments; the paths in them relative to the repository), so ``evaluate.py`` needs no
flag to read it.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETTABLE = ("nearest_allies", "nearest_opponents", "comm_range")
"""Policy kwargs without parameters of their own."""


def _setting(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    if not sep or name not in SETTABLE:
        raise argparse.ArgumentTypeError(f"write NAME=VALUE with NAME one of {SETTABLE}, got {text!r}")
    return name, ast.literal_eval(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder with a final model.zip, or a model archive of a run")
    parser.add_argument("--set", type=_setting, action="append", default=[], metavar="NAME=VALUE",
                        help=f"change a saved locality setting ({', '.join(SETTABLE)})")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "models")
    parser.add_argument("--tag", default="", help="a last part of the file name: how the policy was trained")
    opts = parser.parse_args(argv)

    import torch as th

    from rgr_cli.checkpoints import TRAINER_MEMBER, model_archive
    from rgr_cli.sweep.archive import portable
    from sb3_rgr import RGRPPO, recipes
    from sb3_rgr.transfer import saved_policy_kwargs

    th.set_num_threads(1)
    source = opts.run if opts.run.is_file() else opts.run / "model.zip"
    with zipfile.ZipFile(source) as archive:
        state = json.loads(archive.read(TRAINER_MEMBER))
    state.pop("format", None)
    overrides = dict(opts.set)
    custom = {"policy_kwargs": {**saved_policy_kwargs(source), **overrides}} if overrides else None
    model = RGRPPO.load(source, device="cpu", custom_objects=custom)
    # The file is committed: the run's paths are stored relative to the repository, not to one machine's checkout.
    state["args"] = portable(state["args"], ROOT)
    if overrides:
        state["args"] = {**state["args"], **overrides}
        state["exported_with"] = overrides
    side = state["args"].get("learn")
    parts = [state["task"], state["method"], state["scenario"]]
    parts += [side] if side not in (None, recipes.SIDES[state["task"]][0]) else []
    parts += [opts.tag] if opts.tag else []
    target = opts.out_dir / f"{'_'.join(parts)}.zip"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(model_archive(model, state))
    print(f"{source} -> {target} ({target.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
