"""models/README.md rows of the defender-attacker files, from the study's seed-0 trials' eval JSONs.

Prints a row per finished trial (curriculum -> *_3v5.zip, default run -> *_2v3.zip) and the export commands.
"""
import json
import zipfile
from pathlib import Path

root = Path("runs/paper_presets")
REFS = ("Greedy (scripted)", "Random")


def sr(r):
    star = "" if r["episodes"] == 1000 else "*"
    return f"{r['scenario']}: {r['sr']:.1f} [{r['sr_low']:.1f}, {r['sr_high']:.1f}]{star}"


def load(d, name, keep=None):
    rows = [r for r in json.loads((d / "eval" / f"{name}.json").read_text()) if r["policy"] not in REFS]
    return [r for r in rows if keep is None or r["scenario"] in keep]


def minutes(path):
    return json.loads(zipfile.ZipFile(path).read("rgr_trainer.json"))["elapsed_s"] / 60


rows, exports = [], []
for m in ("cpf-rgr", "transfer", "mlp"):
    flag = "" if m == "cpf-rgr" else f" --method {m}"
    key = f"defender-attacker__{m}__3v5-3v5+2v3__0"
    d = root / key
    if (d / "eval" / "results.json").exists():
        slots = "; its slots see the nearest 2 teammates and 5 attackers at every size" if m == "mlp" else ""
        own = load(d, "results")
        order = ["2v3", "2v4", "4v6", "5v8", "6v9", "7v10", "10v15"]
        rest = load(d, "final") + load(d, "unseen") + load(d, "generalize", {"2v4"})
        rest.sort(key=lambda r: order.index(r["scenario"]))
        rows.append(
            f"| `defender-attacker_{m}_3v5.zip` | `python train.py --preset cpu-defender-attacker{flag}` (seed 0; 3v5 "
            f"with every teammate and attacker in view, 4M env steps at lr 1e-3, -> 3v5+2v3, 307,200 at 3e-4), the "
            f"study's trial `{key}` (`make reproduce`; {minutes(d / 'model.zip'):.1f} min on 2 cores beside another "
            f"trial), then `python models/export.py runs/paper_presets/{key}`{slots} | {sr(own[0])} | "
            f"{'; '.join(map(sr, rest))} |")
        exports.append(f"python models/export.py runs/paper_presets/{key}")
    key = f"defender-attacker__{m}__default-run__2v3__0"
    d = root / key
    if (d / "eval" / "results.json").exists():
        slots = "; its slots see the nearest 1 teammate and 3 attackers at every size" if m == "mlp" else ""
        own = load(d, "results")
        rows.append(
            f"| `defender-attacker_{m}_2v3.zip` | `python train.py --task defender-attacker{flag}` (seed 0: the "
            f"default run, 2M env steps of 64 games), the study's trial `{key}` (`make reproduce`, one process of "
            f"64 games, the update train.py's two workers of 32 make; {minutes(d / 'model.zip'):.1f} min on one "
            f"core beside another trial), then `python models/export.py runs/paper_presets/{key}`{slots} | "
            f"{sr(own[0])} | {'; '.join(map(sr, load(d, 'zero_shot')))} |")
        exports.append(f"python models/export.py runs/paper_presets/{key}")
print("\n".join(rows))
print()
print("\n".join(exports))
