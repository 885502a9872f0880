"""Fit a procedural rigged humanoid's jump from one camera, then from two, and compare.

One view leaves motion along its camera axis open (here: which way the knees bend); a second
camera of the same motion pins it down. With ``--realistic`` both videos are made the way real
video-model features fail (mirror-image vertices share one feature, every feature drifts by 30%
of its length over the clip): the second view still recovers most of what one view misses.

    python examples/fit_two_views.py [out_dir] [--realistic]
"""
import os
import sys
import tempfile

import numpy as np

import md_classic
from md_classic.core.metrics import mpjpe
from md_classic.datasets.synthetic import Realism
from md_classic.datasets.synthetic_rigs import make_rig_case, write_rig_glb

args = [a for a in sys.argv[1:] if a != "--realistic"]
realism = Realism(share=1.0, drift=0.3) if "--realistic" in sys.argv[1:] else None
size = dict(n_frames=12, feature_size=(44, 80), n_channels=32, noise=0.02, realism=realism)
front = make_rig_case("humanoid", "jump", **size)                    # camera 30 degrees around
side = make_rig_case("humanoid", "jump", azimuth_deg=120.0, **size)  # the same motion, 90 degrees further

static = np.repeat(front.gt_joints[:1], len(front.gt_joints), 0)
base = mpjpe(static, front.gt_joints)[1:].mean()
with tempfile.TemporaryDirectory() as tmp:
    rig = os.path.join(tmp, "rig.glb")
    write_rig_glb(rig, front.rig)
    for label, views in (("one view", None), ("two views", [(side.camera, side.features)])):
        result = md_classic.fit(rig, front.camera, front.features, model="skin", views=views, progress=False)
        ratio = mpjpe(result.joints, front.gt_joints)[1:].mean() / base
        print(f"{label}: MPJPE {100 * ratio * base:.1f} cm = {ratio:.2f} of the static first frame's")
result.save(args[0] if args else "fit_two_views_out")
