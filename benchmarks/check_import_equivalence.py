"""Do the decoded samples change when the synthetic benchmark goes through the contract importer?

Renders one small synthetic config (6 cases) with a checkout from before the import stage
(`--base`, whose synthesize wrote a manifest) and with this checkout (synthesize writes the
AffordTissue contract, the import stage reads it), decodes both with the same params, and
compares every dataset of the two samples.h5 stores, then the training targets and the polygon
masks built from their polygons. Prints one line per dataset.

    python benchmarks/check_import_equivalence.py --base /path/to/older/checkout [--work /tmp/equiv]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]


def small_params(repo: Path, data: Path) -> dict:
    p = yaml.safe_load((repo / "params.yaml").read_text())
    p["synth"]["cases"] = 6
    p["synth"]["splits"] = {"train": 0.5, "val": 0.17, "test": 0.33}
    p["data"]["root"] = str(data)
    if "manifest" in p["data"]:  # before the import stage
        p["data"]["manifest"] = str(data / "manifest.csv")
    else:
        p["data"]["input"] = str(data / "index.csv")
    return p


def run(repo: Path, *args) -> None:
    env = dict(os.environ, AFFORDTISSUE_OFFLINE="1", HF_HUB_OFFLINE="1", PYTHONPATH=str(repo / "src"))
    subprocess.run([sys.executable, *map(str, args)], env=env, check=True, capture_output=True, timeout=3600)


def build(repo: Path, work: Path, imported: bool) -> Path:
    work.mkdir(parents=True, exist_ok=True)
    data, params = work / "synthetic", work / "params.yaml"
    params.write_text(yaml.safe_dump(small_params(repo, data)))
    if imported:
        run(repo, repo / "stages/synthesize.py", "--params", params, "--out", data)
        run(repo, repo / "stages/import.py", "--params", params, "--out", work / "imported", "--figures", "")
        manifest = work / "imported" / "manifest.csv"
    else:
        run(repo, repo / "stages/synthesize.py", "--params", params, "--out", data, "--figures", work / "figures")
        manifest = data / "manifest.csv"
    run(repo, repo / "stages/decode.py", "--params", params, "--manifest", manifest, "--out", work / "samples.h5")
    return work / "samples.h5"


def datasets(g, prefix="") -> dict:
    out = {}
    for k, v in g.items():
        out.update(datasets(v, f"{prefix}{k}/") if isinstance(v, h5py.Group) else {f"{prefix}{k}": v[()]})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, type=Path, help="a checkout from before the import stage")
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="equiv-"))
    old = build(args.base.resolve(), work / "base", imported=False)
    new = build(REPO, work / "new", imported=True)
    with h5py.File(old) as fa, h5py.File(new) as fb:
        a, b = datasets(fa), datasets(fb)
        print("only in base:", sorted(set(a) - set(b)), "| only in this checkout:", sorted(set(b) - set(a)))
        for k in sorted(set(a) & set(b)):
            same = a[k].shape == b[k].shape and np.array_equal(a[k], b[k])
            print(f"{k}: {'equal' if same else 'differs'}")
        print("attributes that differ:", sorted(k for k in set(fa.attrs) | set(fb.attrs)
                                                if str(fa.attrs.get(k)) != str(fb.attrs.get(k))))
    sys.path.insert(0, str(REPO / "src"))
    from affordtissue.data.targets import polygon_mask, sample_targets

    pa, pb, size = a["polygons"], b["polygons"], a["frame_size"]
    ta, tb = sample_targets(pa, size, (56, 56), 0.5, 16.0), sample_targets(pb, size, (56, 56), 0.5, 16.0)
    print("training heatmaps, sigmas, centroids equal:", [bool(np.array_equal(x, y)) for x, y in zip(ta, tb)])
    masks = sum(not np.array_equal(polygon_mask(x, int(h), int(w)), polygon_mask(y, int(h), int(w)))
                for x, y, (h, w) in zip(pa, pb, size))
    print(f"polygon masks that differ: {masks} of {len(pa)}; the same vertices in each polygon:",
          all(sorted(map(tuple, x)) == sorted(map(tuple, y)) for x, y in zip(pa, pb)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
