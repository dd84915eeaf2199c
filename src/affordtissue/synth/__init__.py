"""The procedural synthetic cholecystectomy benchmark (docs/design.md section 6): `synthesize`.

Modules: `anatomy` (one patient's layout, world texture, target sites), `tools` (instrument
drawing), `scene` (one event's camera, instrument and occlusion plan), `render` (frames ->
mp4), `dataset` (the whole benchmark, atomically), `contact` (contact sheet), `cli`.
"""

from affordtissue.synth.dataset import assign_pairs, pair_counts, synthesize, timing

__all__ = ["synthesize", "assign_pairs", "pair_counts", "timing"]
