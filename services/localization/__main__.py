"""``goalreach service localization``: the pose stream (stand-in source: SLAM-like noise on ground truth)."""

from __future__ import annotations

import argparse
import os
import sys

from services.localization.core import PoseStandin
from services.localization.node import LocalizationNode
from shared.bus import Bus
from shared.params import ParamsError, load_params
from shared.runtime import serve
from shared.settings import Settings, SettingsError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="goalreach service localization", description=__doc__)
    parser.add_argument(
        "--source",
        choices=["standin"],
        default="standin",
        help="pose source (the stereo pipeline will be the second)",
    )
    parser.add_argument("--seed", type=int, help="noise seed; overrides GOALREACH_SEED")
    args = parser.parse_args(argv)
    try:
        settings = Settings.from_env(os.environ)
        if args.seed is not None:
            settings = settings.with_updates(seed=args.seed)
        params = load_params(settings.profile)
    except (SettingsError, ParamsError) as exc:
        sys.stderr.write(f"goalreach service localization: {exc}\n")
        return 2

    def build(bus: Bus) -> LocalizationNode:
        return LocalizationNode(bus, settings, PoseStandin(params.localization, settings.seed))

    return serve("localization", settings, build)


if __name__ == "__main__":
    sys.exit(main())
