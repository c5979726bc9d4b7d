"""A fixed corpus of measurements, every number as an exact float (hex), written to JSON.

Periodic and coded renders, options, the real sample image (when ``PHASEPOSE_SAMPLE_DATA``
points at it), failure cases and one ``measure_stack`` table. Two runs on the same machine
compare bit for bit, so a refactoring that must not change behaviour can be checked::

    python examples/regression_corpus.py before.json     # on the old code
    python examples/regression_corpus.py after.json      # on the new code
    cmp before.json after.json
"""

import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np

import phasepose
import synth


def hexed(v):
    """``v`` with every float as its exact hex string (nested lists, dicts, dataclasses)."""
    if isinstance(v, float):
        return v.hex()
    if isinstance(v, (np.floating,)):
        return float(v).hex()
    if isinstance(v, np.ndarray):
        return hexed(v.tolist())
    if isinstance(v, (list, tuple)):
        return [hexed(x) for x in v]
    if isinstance(v, dict):
        return {k: hexed(x) for k, x in v.items()}
    if dataclasses.is_dataclass(v):
        return hexed(dataclasses.asdict(v))
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def record(m):
    """A measurement's fields and its centre point, hexed."""
    d = {f.name: getattr(m, f.name) for f in dataclasses.fields(m)}
    d["center_um"] = tuple(m.center_um)
    return hexed(d)


def pose_at(cu, cv, th):
    """The pose that puts target point (cu, cv) um at the image centre (t = -R c)."""
    c, s = math.cos(th), math.sin(th)
    return (-(c * cu - s * cv), -(s * cu + c * cv), th)


cases = []
per = phasepose.PeriodicPattern(period_um=9.0)
cod = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
rng = np.random.default_rng(7)
for k in range(8):
    n = [128, 256, 512, 300][k % 4]
    px = [0.9, 0.6, 1.2, 1.5][k % 4]
    pose = (
        float(rng.uniform(-5, 5)),
        float(rng.uniform(-5, 5)),
        float(rng.uniform(-0.7, 0.7)),
    )
    cam = synth.Camera(shape=(n, n), pixel_size_um=px)
    cases.append((f"periodic{k}", per, synth.render(per, pose, cam, rng=k), {}))
for k in range(6):
    shape = [(856, 1024), (512, 512), (600, 800)][k % 3]
    px = [0.6, 0.45, 0.7][k % 3]
    pose = pose_at(
        float(rng.uniform(2000, 30000)),
        float(rng.uniform(2000, 30000)),
        float(rng.uniform(-3.1, 3.1)),
    )
    cam = synth.Camera(shape=shape, pixel_size_um=px)
    cases.append((f"coded{k}", cod, synth.render(cod, pose, cam, rng=100 + k), {}))
# options
cases.append(("periodic_uniform", per, cases[1][2], {"weighting": "uniform"}))
cases.append(("periodic_roi", per, cases[2][2], {"roi": (50, 400, 60, 450)}))
cases.append(("coded_max_p_wrong", cod, cases[9][2], {"max_p_wrong": 1e-6}))
# failures
cases.append(
    ("noise_only", per, np.random.default_rng(1).normal(100, 5, (256, 256)), {})
)
cases.append(
    (
        "coded_small",
        cod,
        synth.render(
            cod,
            pose_at(5000, 7000, 0.3),
            synth.Camera(shape=(256, 256), pixel_size_um=0.6),
            rng=3,
        ),
        {},
    )
)
cases.append(("flat", per, np.full((128, 128), 50.0), {}))
data = Path(
    os.environ.get(
        "PHASEPOSE_SAMPLE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"
    )
)
real = cv2.imread(str(data / "megarena-12bit-9um.jpg"), cv2.IMREAD_GRAYSCALE)
if real is None:
    print(f"no real sample image in {data}: its cases are left out")
else:
    cases.append(("real", cod, real, {}))
    cases.append(("real_periodic", per, real, {}))
    cases.append(("real_crop", per, real[300:556, 400:656], {}))

out = {}
for name, pat, img, kw in cases:
    try:
        out[name] = record(phasepose.measure(img, pat, **kw))
    except Exception as e:
        out[name] = {"error": type(e).__name__, "message": str(e)}
# stack through measure_stack
res = phasepose.measure_stack(np.stack([c[2] for c in cases[:1]] * 3), per)
out["stack_table"] = {
    k: [x.hex() if isinstance(x, float) else str(x) for x in np.asarray(v).tolist()]
    for k, v in res.table.items()
}
json.dump(out, open(sys.argv[1], "w"), indent=1, sort_keys=True)
print(
    len(out),
    "cases;",
    sum("error" in v for v in out.values() if isinstance(v, dict)),
    "errors",
)
