"""Fit from files, as a pipeline would: mesh + camera JSON + dumped feature video.

    python examples/fit_files.py mesh.obj params.json features.pt out_dir
"""
import sys

import md_classic
from md_classic.errors import InputError
from md_classic.optimize import OptimizeOptions

mesh, camera, features, out = sys.argv[1:5]
try:
    result = md_classic.fit(mesh, camera, features, reference_frame=0,
                            options=OptimizeOptions(time_limit=600), progress=True)
except InputError as e:  # one line naming the file and the problem
    sys.exit(f"skipping asset: {e}")
result.save(out, fps=16)
print(out, "loss", round(result.loss, 5), "mean fit error", float(result.fit_error.mean()))
