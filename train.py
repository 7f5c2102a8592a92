"""Train CPF-RGR, TRANSFER or the MLP baseline on predator-prey or defender-attacker, then print the MR / SR / EL table.

    python train.py                                   # CPF-RGR, predator-prey 5v2, about 10 minutes on 2 cores
    python train.py --method transfer --task defender-attacker --agents 3 --opponents 5
    python train.py --preset cpu-predator-prey        # 5v2 -> 10v4+5v2 -> 15v5+5v2, sized for a 2-core CPU
    python train.py --preset paper-predator-prey      # the paper's model, settings and curriculum 5v2 -> ... -> 20v6
    python train.py --learn prey --opponent-policy models/predator-prey_cpf-rgr_5v2.zip   # the other side learns
    python train.py --self-play                       # both sides by turns, against pools of each other's snapshots
    python train.py --run-dir runs/x --resume         # continue a killed run from its newest checkpoint
    python train.py --help                            # every option, in groups (docs/cli.md)
"""

from __future__ import annotations

import sys

from rgr_cli.errors import exit_on_error


def main(argv: list[str] | None = None) -> int:
    from rgr_cli.parsing import parse_train

    invocation = parse_train(sys.argv[1:] if argv is None else argv)
    if invocation.args.self_play:
        from rgr_cli.selfplay import run_self_play

        return run_self_play(invocation)
    from rgr_cli.training import run_training

    return run_training(invocation)


if __name__ == "__main__":
    exit_on_error(main)
