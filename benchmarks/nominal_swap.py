"""The `ers` CLI with the `scene` condition's nominal swapped, to screen a nominal through the
solver before it is built in (docs/benchmarks-conditioning.md, "Session 13").

    python benchmarks/nominal_swap.py --features f_speed,f_accel,... [--fit narrowest] \
        fit TW -o S --alpha 1,0.9,0.5 --condition scene --work-limit 800
    ers evaluate TW --sets S -o E      # the sets carry the nominal's coefficients

`--features` replaces `SCENE_FEATURES`; `--fit narrowest` replaces the ridge fit by the per-step
Chebyshev fit of `scene_nominal.narrowest` (the training hull along x as narrow as a linear
nominal on those features makes it). Everything after the options is an `ers` command line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

import pipelines.conditioning as conditioning  # noqa: E402
from scene_nominal import narrowest  # noqa: E402  (benchmarks/)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--features", required=True, help="comma-separated f_* columns")
    ap.add_argument("--fit", choices=("ridge", "narrowest"), default="ridge")
    args, rest = ap.parse_known_args()
    features = tuple(f for f in args.features.split(",") if f)
    ridge = conditioning.fit_nominal

    def fit(windows, source="<windows>", features=features):
        if args.fit == "ridge":
            return ridge(windows, source, features)
        X = conditioning._points(windows, source)
        t = np.arange(X.shape[1]) * float(windows["dt"][0])
        r = X - windows["v0"].to_numpy()[:, None] * t[None, :]
        F = conditioning._features(windows, features, source)
        return conditioning.Nominal(features, narrowest(r, F))

    conditioning.fit_nominal = fit  # (looked up at call time inside the module)
    from ers_cli.main import cli

    cli(rest, prog_name="ers")


if __name__ == "__main__":
    main()
