#!/usr/bin/env python3
"""Read a scatterscan session's estimate with OpenEXR and numpy.

    python3 read_estimate.py SESSION_DIR

`results/estimate.json` names the colour channels and each one's Gaussian
widths (pixels); `results/weights.exr` holds the weight map `w<h>.<C>` of
Gaussian h in channel C, and `rho.<C>` where the surface reflectance was
fitted (docs/session-format.md, docs/estimator.md). Prints one JSON line:
the channels, the widths, the region's size, and per channel the mean total
albedo (the sum of the weights) and, where fitted, the mean reflectance.

Needs `pip install OpenEXR numpy` (tested with OpenEXR 3.5.3, numpy 2.4).
"""

import json
import pathlib
import sys

import numpy as np
import OpenEXR


def weight_maps(session: pathlib.Path) -> dict:
    """Every channel of results/weights.exr as a float32 array, row 0 on top."""
    with OpenEXR.File(str(session / "results" / "weights.exr")) as exr:
        return {name: np.array(ch.pixels, dtype=np.float32) for name, ch in exr.channels().items()}


def main(session: pathlib.Path) -> dict:
    summary = json.loads((session / "results" / "estimate.json").read_text())
    maps = weight_maps(session)
    report = {"channels": [], "sigmas_px": {}, "albedo_mean": {}, "rho_mean": {}}
    for channel in summary["channels"]:
        c, sigmas = channel["channel"], channel["sigmas_px"]
        albedo = sum(maps[f"w{h}.{c}"] for h in range(len(sigmas)))
        report["channels"].append(c)
        report["sigmas_px"][c] = sigmas
        report["albedo_mean"][c] = float(albedo.mean())
        if f"rho.{c}" in maps:
            report["rho_mean"][c] = float(maps[f"rho.{c}"].mean())
        report["height"], report["width"] = albedo.shape
    return report


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(json.dumps(main(pathlib.Path(sys.argv[1]))))
