"""Benchmarks (GPU). ``python -m experiments.benchmark world|locomotion|navigator|navigator_parts|dataset|eval|scaling [flags]``;
JSON under bench/results/."""

from __future__ import annotations

import sys

SUITES = ("world", "locomotion", "navigator", "navigator_parts", "dataset", "eval", "scaling")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in SUITES:
        sys.exit(
            f"usage: python -m experiments.benchmark {{{'|'.join(SUITES)}}} [flags]; got {argv[:1]}"
        )
    if argv[0] == "world":
        from bench import world

        world.main(argv[1:])
    elif argv[0] == "locomotion":
        from bench import locomotion

        locomotion.main(argv[1:])
    elif argv[0] == "navigator":
        from bench import navigator

        navigator.main(argv[1:])
    elif argv[0] == "navigator_parts":
        from bench import navigator_parts

        navigator_parts.main(argv[1:])
    elif argv[0] == "dataset":
        from bench import dataset

        dataset.main(argv[1:])
    elif argv[0] == "eval":
        from bench import eval as eval_bench

        eval_bench.main(argv[1:])
    elif argv[0] == "scaling":
        from bench import scaling

        scaling.main(argv[1:])


if __name__ == "__main__":
    main()
