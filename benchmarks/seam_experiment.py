"""The seam experiment (paper Fig. 3), measured: each rendering method looking straight at U = 0.

The torus phantom (0.7 x 0.7 x 1.0 mm) is textured, then rendered unlit with each method and
four independent noise textures, in three close views of the U = 0/2 seam. The seam contrast is
the mean intensity change across the seam band divided by the change over the same pixels when
the seam is moved half-way round (1 = invisible; two-sided, so folds and jumps both count).
Saves the first view of each method to docs/seam_<method>.png.

    .venv/bin/python benchmarks/seam_experiment.py
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from common import REPO, table

from ColonTextureLib import pipeline
from ColonTextureLib.evaluation import seam
from ColonTextureLib.outputs.textures import write_png
from ColonTextureLib.synthetic import phantoms


def main() -> None:
    torus = phantoms.torus_phantom(spacing=(0.7, 0.7, 1.0))
    result = pipeline.texture_mask(torus.mask, torus.geometry, closed=True)
    experiment = seam.seam_experiment(result.surface, size=(900, 700))
    rows = []
    for method, (images, measure) in experiment.items():
        write_png(images[0], REPO / "docs" / f"seam_{method}.png")
        rows.append(
            {
                "method": method,
                "contrast": measure.contrast,
                "paired": measure.paired_ratio,
                "same_image": measure.same_image_ratio,
            }
        )
    print("\nSeam contrast on the torus (1.00 = no visible seam; 3 views x 4 noise textures)\n")
    print(
        table(
            rows,
            [
                ("method", "method"),
                ("contrast", "seam contrast"),
                ("paired", "seam / seam moved away"),
                ("same_image", "seam / elsewhere in the image"),
            ],
        )
    )


if __name__ == "__main__":
    main()
