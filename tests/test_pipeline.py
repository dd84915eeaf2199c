"""The whole DVC pipeline on a tiny config in a temporary git repository.

Checks that `dvc repro` runs every stage end to end and that `dvc exp run -S decoder=cross_attn`
reruns only what depends on the decoder (train, evaluate, and the report that reads them).
"""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]

TINY = {
    "synth": {"cases": 6, "events_per_case": 2, "width": 160, "height": 96, "fps": 10,
              "pre_action_s": 2.0, "lead_in_s": 1.0, "post_action_s": 0.2},
    "clip": {"frames": 4, "stride": 2, "px": [32, 32]},
    "targets": {"px": [16, 16]},
    "sampling": {"train_frames": 2, "val_frames": 2, "eval_frames": 2, "min_pre_action": 4},
    "model": {"dim": 32, "depth": 1, "heads": 2, "text_hidden": 32},
    "train": {"epochs": 2, "batch_size": 8},
    "vision_encoder": {"batch_size": 16},
}


def tiny_params() -> dict:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for sec, vals in TINY.items():
        params[sec].update(vals)
    params["stores"]["video"] = {"efficientnet_lite0_clip": {"encoder": "efficientnet_lite0", "context": "clip"}}
    params["ablations"]["seeds"] = [0]
    params["ablations"]["variants"] = {"full": {}, "no_tool": {"prompt.drop": ["tool"]}}
    return params


def make_project(tmp: Path, params: dict) -> Path:
    proj = tmp / "proj"
    proj.mkdir()
    for name in ("dvc.yaml", "stages", "src", "metrics/external", "presets", "data/weights"):
        src = ROOT / name
        (proj / name).parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy)(src, proj / name)
    (proj / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    run(["git", "init", "-q"], proj)
    run(["git", "config", "user.email", "test@example.org"], proj)
    run(["git", "config", "user.name", "test"], proj)
    run([dvc(), "init", "-q"], proj)
    run([dvc(), "config", "core.analytics", "false"], proj)
    (proj / ".gitignore").write_text("__pycache__/\n")
    run(["git", "add", "-A"], proj)
    run(["git", "commit", "-qm", "tiny project"], proj)
    return proj


def dvc() -> str:
    return str(Path(sys.executable).with_name("dvc"))


# A subprocess (dvc, git, the CLI) of the tiny project that runs longer than this has hung.
SUBPROCESS_TIMEOUT_S = 1200


def run(cmd, cwd, timeout: float = SUBPROCESS_TIMEOUT_S) -> str:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", OMP_NUM_THREADS="2")
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{cmd} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout + out.stderr


def ran_stages(log: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", log))


@pytest.mark.slow
def test_tiny_pipeline_end_to_end_and_decoder_change_reruns_only_train_and_evaluate(tiny_project, tmp_path):
    # conftest's tiny_project ran `dvc repro` on make_project(tiny_params()) in three steps and
    # committed each ("baseline run" is its last commit)
    proj = tiny_project.copy_to(tmp_path / "proj")
    first = "".join(tiny_project.logs.values())
    assert {"synthesize", "import", "decode", "train", "evaluate", "report", "ablate@full"} <= ran_stages(first)
    assert "Data and pipelines are up to date" in run([dvc(), "status"], proj)
    full = json.loads((proj / "metrics/full.json").read_text())
    assert 0 <= full["overall"]["pck@0.1"] <= 1 and full["overall"]["n"] > 0
    assert set(json.loads((proj / "metrics/baselines.json").read_text())) == {"pair_prior", "centre_prior"}
    for report in ("reports/results.md", "reports/ablations.md"):
        assert "this run" in (proj / report).read_text()
    page = (proj / "reports/index.html").read_text()
    assert page.count('<div class="strip">') >= 2 and "data:image/png;base64," in page
    plots = run([dvc(), "plots", "show", "--json"], proj)
    assert "pck_by_time.csv" in plots and "ablations.csv" in plots and "index.html" not in plots
    run(["git", "add", "-A"], proj)
    run(["git", "commit", "-qm", "plots shown"], proj)

    second = run([dvc(), "exp", "run", "-S", "decoder=cross_attn"], proj)
    assert ran_stages(second) == {"train", "evaluate", "monitor", "report"}, second[-2000:]


@pytest.mark.slow
def test_a_dataset_in_the_affordtissue_contract_runs_with_dvc_repro_and_import_settings_are_params(tmp_path):
    """The paper's annotation contract (index CSV, clip JSONs, mp4 clips and frame folders, two
    sources, the authors' absolute paths) as written by tests/contract_data.py: `dvc repro` with
    data.source pointing at it runs every stage, no hand edits; an importer setting shows in
    `dvc params diff` and reruns import and what follows."""
    from contract_data import write_contract

    index = write_contract(tmp_path / "contract")
    params = tiny_params()
    params["data"] = {"source": "affordtissue", "input": str(index), "root": str(tmp_path / "contract")}
    params["sampling"].update(min_pre_action=1)  # one clip is annotated on one frame only
    params["ablations"]["variants"] = {"full": {}}
    proj = make_project(tmp_path, params)
    log = run([dvc(), "repro"], proj)
    assert {"import", "decode", "embed_text", "embed_video@efficientnet_lite0_clip", "train", "evaluate",
            "report"} <= ran_stages(log)
    summary = json.loads((proj / "data/imported/summary.json").read_text())
    assert summary["events"] == 8 and summary["events_per_split"] == {"train": 4, "val": 2, "test": 2}
    full = json.loads((proj / "metrics/full.json").read_text())
    assert full["overall"]["n"] == 2 * 2 and set(full["per_pair"]) >= {"dissect-hook", "grasp-grasper"}
    run(["git", "add", "-A"], proj)
    run(["git", "commit", "-qm", "contract run"], proj)

    p = yaml.safe_load((proj / "params.yaml").read_text())
    p["importer"]["affordtissue"]["on_unknown_pair"] = "skip"
    p["importer"]["actions"].pop("cutting")  # the scissors clip's "Cutting" no longer maps: skipped
    (proj / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))
    diff = run([dvc(), "params", "diff"], proj)
    assert "importer.affordtissue.on_unknown_pair" in diff and "importer.actions" in diff, diff
    again = run([dvc(), "repro", "evaluate"], proj)
    assert {"import", "decode", "embed_video@efficientnet_lite0_clip", "train", "evaluate"} <= ran_stages(again)
    assert "synthesize" not in ran_stages(again)
    summary = json.loads((proj / "data/imported/summary.json").read_text())
    assert summary["events"] == 7 and summary["skipped"] == {"unknown_pair:scissors/cutting": 1}


DEV = ROOT.parent / "shared" / "realdata" / "cholect50-dev"


@pytest.mark.slow
@pytest.mark.skipif(not (DEV / "labels" / "VID70.json").exists(),
                    reason="the CholecT50 development videos are not beside the checkout")
def test_own_manifest_from_a_cholect50_video_runs_end_to_end(tmp_path):
    """Bring-your-own-data: `data.source: manifest` runs every stage on a ready manifest (here the
    one `affordtissue import-cholect50` writes)."""
    params = tiny_params()
    params["data"] = {"source": "manifest", "input": "data/cholect50/manifest.csv", "root": str(DEV / "videos")}
    params["decode"]["missing_frames"] = "hold"   # the development folders keep labelled frames only
    params["clip"].update(frames=4, stride=1)
    params["sampling"].update(train_frames=2, val_frames=2, eval_frames=2, min_pre_action=4)
    params["eval"]["split"] = "train"  # one video, hence one case and one split
    params["ablations"]["variants"] = {"full": {}}
    proj = make_project(tmp_path, params)
    run([str(Path(sys.executable).with_name("affordtissue")), "import-cholect50",
         "--labels", str(DEV / "labels" / "VID70.json"), "--frames-root", str(DEV / "videos"),
         "--out", "data/cholect50/manifest.csv", "--anticipation-s", "5"], proj)
    rows = (proj / "data/cholect50/manifest.csv").read_text().splitlines()[1:]
    events = sum("cholect50," in r and not r.endswith(",concurrent") for r in rows)  # onset events
    log = run([dvc(), "repro"], proj)
    assert {"import", "decode", "train", "evaluate", "baselines", "report"} <= ran_stages(log)
    assert not (proj / "data/synthetic/videos").exists()  # nothing synthetic was rendered
    full = json.loads((proj / "metrics/full.json").read_text())
    assert events >= 5 and full["overall"]["n"] == 2 * events  # 2 frames per event
    assert set(full["per_pair"]) >= {"grasp-grasper", "dissect-hook"}


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "presets").glob("*.yaml")))
def test_every_checked_in_preset_names_only_params_keys(name):
    from affordtissue.pipeline.exp_preset import preset_command

    cmd = preset_command(name, params_path=ROOT / "params.yaml", dvc_args=(), dvc="dvc")
    assert cmd[:3] == ["dvc", "exp", "run"] and "-S" in cmd


def test_preset_overrides_are_checked_as_dvc_applies_them(tmp_path):
    """A mapping given with -S merges into the one it replaces (as DVC's Hydra overrides do), and
    `-S '~key'` removes a key: the check sees what `dvc exp run` will run."""
    from dvc.utils.hydra import apply_overrides as dvc_apply

    from affordtissue.config import ConfigError
    from affordtissue.pipeline.exp_preset import preset_command

    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(tiny_params(), sort_keys=False))  # variants: full, no_tool
    shutil.copytree(ROOT / "presets", tmp_path / "presets")
    sets = ["ablations.variants={full:{}}", "~ablations.variants.no_tool", "~stores.video.pixels_clip"]
    cmd = preset_command("cholect50", params_path=params, extra_sets=sets, dvc="dvc")
    assert cmd[-6:] == [x for s in sets for x in ("-S", s)]
    dvc_apply(str(params), [b for a, b in zip(cmd, cmd[1:]) if a == "-S"])  # what `dvc exp run` does
    applied = yaml.safe_load(params.read_text())
    assert set(applied["ablations"]["variants"]) == {"full", "pixels_control"}  # merged, then removed
    assert "pixels_clip" not in applied["stores"]["video"]
    params.write_text(yaml.safe_dump(tiny_params(), sort_keys=False))
    with pytest.raises(ConfigError, match="no such key to remove"):
        preset_command("cholect50", params_path=params, extra_sets=["~ablations.variants.nothere"], dvc="dvc")


@pytest.mark.slow
def test_the_paper_preset_runs_end_to_end_on_a_tiny_offline_stand_in(tiny_project, tmp_path):
    """`affordtissue exp-preset paper`, the command a user runs with the real weights, here with a
    tiny local SigLIP 2 checkpoint and local Kinetics-shaped state dicts in their place (and the
    tiny clip, model and schedule), offline; on a copy of the tiny project's committed run."""
    import torch
    from test_encoders import _tiny_siglip2_folder
    from torchvision.models.video import r3d_18, swin3d_t

    from affordtissue.data.prompts import all_prompts

    p = tiny_params()
    proj = tiny_project.copy_to(tmp_path / "proj")
    weights = proj / "data" / "weights"  # the embed stages' dependency: they refuse weights elsewhere
    torch.manual_seed(0)
    torch.save(swin3d_t().state_dict(), weights / "swin3d_t.pth")
    torch.save(r3d_18().state_dict(), weights / "r3d_18.pth")
    _tiny_siglip2_folder(weights / "siglip2", all_prompts(p["text_encoder"]["template"], p["text_encoder"]["surgery"])[0])
    # 250 MB of state dicts: tracked by DVC as data/weights/README.md advises, not staged into git
    # by `dvc exp run`
    run([dvc(), "add", "data/weights/swin3d_t.pth", "data/weights/r3d_18.pth"], proj)
    stand_in = [f"text_encoder.siglip2_model={weights / 'siglip2'}",
                f"vision_encoder.weights={{swin3d_t:{weights / 'swin3d_t.pth'},r3d_18:{weights / 'r3d_18.pth'}}}",
                "clip.frames=4", "clip.stride=2", "clip.px=[32,32]", "model.patch=8", "train.epochs=2",
                "ablations.seeds=[0]"]
    # The matrix's rows that read the preset's own encoders (the base, BERT, r3d_18, no language);
    # the rows that change only decoder or prompt settings run in the default matrix's tests.
    stand_in += [f"~ablations.variants.{v}" for v in ("cross_attn", "no_augmentation", "no_action",
                                                       "no_previous_frames", "no_tool", "pixels_control")]
    stand_in += ["~stores.video.swin3d_t_frame", "~stores.video.pixels_clip"]
    cmd = [str(Path(sys.executable).with_name("affordtissue")), "exp-preset", "paper"]
    for s in stand_in:
        cmd += ["-S", s]
    log = run(cmd, proj)
    assert {"embed_text", "train", "evaluate", "report", "ablate@text_minilm", "ablate@full",
            "ablate@vision_r3d_18"} <= ran_stages(log)
    assert not {"ablate@no_tool", "embed_video@pixels_clip"} & ran_stages(log)  # `-S '~key'` removed them
    params = yaml.safe_load((proj / "params.yaml").read_text())
    assert params["text_encoder"]["name"] == "siglip2" and params["train"]["lr"] == 1e-4
    assert params["ablations"]["base"]["text_encoder.name"] == "siglip2"
    assert sorted(p.name for p in (proj / "data/embeddings/text").iterdir()) == ["minilm.zarr", "none.zarr", "siglip2.zarr"]
    import zarr

    text = dict(zarr.open_group(str(proj / "data/embeddings/text/siglip2.zarr"), mode="r").attrs)
    video = dict(zarr.open_group(str(proj / "data/embeddings/video_swin3d_t_clip.zarr"), mode="r").attrs)
    assert text["encoder"] == "siglip2" and video["weights"] == str(weights / "swin3d_t.pth")
    full = json.loads((proj / "metrics/full.json").read_text())
    assert full["model"]["text_encoder"] == "siglip2" and full["overall"]["n"] > 0
    bert = json.loads((proj / "metrics/ablation_runs/text_minilm.json").read_text())
    assert bert["runs"]["0"]["run"]["text_encoder"] == "minilm"  # the BERT row trained for real
    assert "BERT-based text encoder | this run" in (proj / "reports/ablations.md").read_text()


DEV = ROOT.parent / "shared" / "realdata" / "cholect50-dev"


@pytest.mark.slow
@pytest.mark.skipif(not DEV.exists(), reason="the shared CholecT50 development videos are not beside the checkout")
def test_the_cholect50_preset_runs_on_the_sparse_development_videos(tmp_path):
    """Label files + sparse 1 fps frame folders -> reports through the documented command
    (`exp-preset cholect50` naming the labels, the frames and a case split: the import stage reads
    them), with tiny model settings."""
    proj = make_project(tmp_path, tiny_params())
    bin_ = Path(sys.executable).parent
    tiny = ["clip.px=[32,32]", "clip.frames=4", "train.epochs=2", f"data.root={DEV / 'videos'}",
            f"data.input={DEV / 'labels'}", "++importer.cholect50.splits={VID68: train, VID70: val, VID73: test}",
            "ablations.seeds=[0]", "vision_encoder.stages.efficientnet_lite0=[2,3]",
            # DVC merges a mapping given to -S into the one it replaces: the preset's pixels control
            # (model.patch 4 for 224 px) stays, at the tiny clip's patch
            "ablations.variants.pixels_control={vision_encoder.name: pixels, model.patch: 8}"]
    # The preset's own matrix row (its pixels control) beside the base, and the stores they read.
    tiny += ["~ablations.variants.no_tool", "~stores.video.efficientnet_lite0_frame", "~stores.video.swin3d_t_clip"]
    cmd = [str(bin_ / "affordtissue"), "exp-preset", "cholect50"]
    for s in tiny:
        cmd += ["-S", s]
    log = run(cmd, proj)
    assert {"import", "decode", "train", "evaluate", "baselines", "report"} <= ran_stages(log)
    summary = json.loads((proj / "data/imported/summary.json").read_text())
    assert summary["videos"] == 3 and summary["cases_per_split"] == {"train": 1, "val": 1, "test": 1}
    assert "missing frames stood in for" in log  # the sparse folders were held, and it says so
    full = json.loads((proj / "metrics/full.json").read_text())
    assert full["overall"]["n"] > 0
    assert "centre prior baseline" in (proj / "reports/results.md").read_text()


@pytest.mark.slow
def test_an_edit_reruns_only_the_stages_that_run_the_edited_file(tiny_project, tmp_path):
    """dvc.yaml's code deps are each stage's import closure: a comment added to the CholecT50
    importer, the report's HTML or the swin3d_t builder is no reason to retrain; one added to the
    decoders is, for the main model and every ablation."""
    proj = tiny_project.copy_to(tmp_path / "proj")
    pkg = proj / "src" / "affordtissue"
    ablates = {s for s in ran_stages("".join(tiny_project.logs.values())) if s.startswith("ablate@")}
    assert ablates

    def status_after_edit(rel: str) -> set[str]:
        path = pkg / rel
        before = path.read_text()
        path.write_text(before + "\n# a one-line comment\n")
        try:
            env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
            out = subprocess.run([dvc(), "status", "--json"], cwd=proj, env=env, capture_output=True, text=True,
                                 timeout=SUBPROCESS_TIMEOUT_S)
            assert out.returncode == 0, out.stderr
            return set(json.loads(out.stdout or "{}"))
        finally:
            path.write_text(before)

    for rel in ("data/importers/cholect50.py", "evaluation/html.py", "encoders/torchvideo.py"):
        listed = status_after_edit(rel)
        assert listed, f"{rel}: no stage lists it"
        assert not {s for s in listed if s in ("train", "evaluate") or s.startswith("ablate@")}, (rel, listed)
    listed = status_after_edit("model/decoders.py")
    assert {"train", "evaluate"} | ablates <= listed, listed
