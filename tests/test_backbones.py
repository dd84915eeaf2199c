"""Frozen backbones by name (docs/pipeline.md, "Encoders"): timm-<architecture> and
hf-<org>--<repo> vision encoders, hf- text encoders; tiny random-weight models, no network."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from affordtissue.config import ConfigError, validate
from affordtissue.encoders.video import check_weights, load_video_encoder
from affordtissue.encoders.weights import EncoderWeightsMissing, file_sha256

FETCH = "affordtissue fetch-weights --params params.yaml"


def tiny_videomae(folder, size=32, frames=4):
    """A random VideoMAE (patch 16, tubelet 2) saved with save_pretrained."""
    from transformers import VideoMAEConfig, VideoMAEModel

    torch.manual_seed(0)
    VideoMAEModel(VideoMAEConfig(image_size=size, patch_size=16, num_frames=frames, tubelet_size=2, hidden_size=32,
                                 num_hidden_layers=1, num_attention_heads=2, intermediate_size=64)).save_pretrained(folder)
    return folder


def tiny_bert(folder, prompts):
    """A random BERT-style text model with a word-level tokenizer over the prompts' words."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import BertConfig, BertModel, PreTrainedTokenizerFast

    words = sorted({w for p in prompts for w in p.lower().replace(".", " . ").replace(":", " : ").split()})
    vocab = {t: i for i, t in enumerate(["[PAD]", "[UNK]", "[CLS]", "[SEP]", *words])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="[UNK]", pad_token="[PAD]",
                                   cls_token="[CLS]", sep_token="[SEP]", model_max_length=64)
    torch.manual_seed(0)
    BertModel(BertConfig(vocab_size=len(vocab), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=64, max_position_embeddings=128)).save_pretrained(folder)
    fast.save_pretrained(folder)
    return folder


def timm_file(arch, path, seed=0):
    import timm
    from safetensors.torch import save_file

    torch.manual_seed(seed)
    sd = timm.create_model(arch).state_dict()
    save_file(sd, str(path)) if str(path).endswith(".safetensors") else torch.save(sd, path)
    return path


def clips(n=2, t=4, px=32):
    return np.random.default_rng(0).integers(0, 256, (n, t, px, px, 3), dtype=np.uint8)


def params_with(**over):
    from conftest import tiny_params

    from affordtissue.config import apply_overrides, thaw

    return thaw(apply_overrides(tiny_params(), over, validate_result=False))


def with_store(name, stages, weights="none", **over):
    from conftest import tiny_params

    p = tiny_params()
    return params_with(**{
        "stores.video": {**p["stores"]["video"], f"{name}_clip": {"encoder": name, "context": "clip"}},
        "vision_encoder.weights": {**p["vision_encoder"]["weights"], name: weights},
        "vision_encoder.stages": {**p["vision_encoder"]["stages"], name: stages}, **over})


def one_line_error(kind, fn, match):
    with pytest.raises(kind, match=match) as e:
        fn()
    assert "\n" not in str(e.value), str(e.value)
    return str(e.value)


# ---- the timm path ----

def test_the_generic_timm_path_on_the_lite_wheel_gives_the_builtin_efficientnet_lite0_values(tmp_path):
    """timm-tf_efficientnet_lite0 given the wheel's weights (in timm's key names) is the built-in
    efficientnet_lite0: the same network, stages and statistics, and float16 store values within
    three float16 steps (the built-in folds BatchNorm into its convolutions: another sum order)."""
    import timm
    from safetensors.torch import save_file

    from affordtissue.encoders.common import read_state_dict
    from affordtissue.encoders.frame import fp16_steps, map_by_position, network_order
    from affordtissue.encoders.weights import wheel_weights_path

    net = timm.create_model("tf_efficientnet_lite0")
    sd = map_by_position(network_order(read_state_dict(wheel_weights_path("efficientnet_lite0"))), net, "wheel")
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "lite0.safetensors"))
    builtin = load_video_encoder("efficientnet_lite0", "imagenet", [2, 3], 0, "cpu", "none")
    generic = load_video_encoder("timm-tf_efficientnet_lite0", str(tmp_path / "lite0.safetensors"), [2, 3], 0, "cpu", "none")
    assert generic.mean == builtin.mean and generic.std == builtin.std
    assert generic.info["state_sha256"] == builtin.info["state_sha256"]
    x = clips(2, 4, 48)
    for a, b in zip(builtin.embed(x), generic.embed(x)):
        assert a.shape == b.shape
        a16, b16 = a.numpy().astype(np.float16), b.numpy().astype(np.float16)
        assert float(fp16_steps(a16, b16).max()) <= 3.0 and np.mean(a16 == b16) > 0.95


def test_a_timm_vit_gives_its_patch_grid_and_a_patch14_grid_is_resized_to_the_stride_grid():
    vit = load_video_encoder("timm-test_vit", "none", [3], 0, "cpu", "none")
    assert [tuple(f.shape) for f in vit.embed(clips(1, 4, 40))] == [(1, 128, 3, 3)]  # ceil(40/16), mean + t0
    dino = load_video_encoder("timm-vit_small_patch14_dinov2", "none", [3], 0, "cpu", "none")
    assert [tuple(f.shape) for f in dino.embed(clips(1, 2, 32))] == [(1, 768, 2, 2)]  # 3x3 patches -> 2x2
    assert dino.info["native_strides"] == {"stage3": 14} and "resized" in dino.info["input"]


def test_timm_hub_weights_load_offline_from_the_hugging_face_cache(tmp_path, monkeypatch):
    """`hub`: timm's pretrained file (timm/<arch>.<tag>) from the cache, its commit and sha256 recorded."""
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("AFFORDTISSUE_OFFLINE", "1")
    snap = tmp_path / "hub" / "models--timm--test_resnet.r160_in1k"
    (snap / "snapshots" / ("c" * 40)).mkdir(parents=True)
    (snap / "refs").mkdir()
    (snap / "refs" / "main").write_text("c" * 40)
    f = timm_file("test_resnet", snap / "snapshots" / ("c" * 40) / "model.safetensors", seed=3)
    enc = load_video_encoder("timm-test_resnet", "hub", [2, 3], 0, "cpu", "none")
    assert enc.info["hub_id"] == "timm/test_resnet.r160_in1k" and enc.info["hub_revision"] == "c" * 40
    assert enc.info["weights_sha256"] == file_sha256(f)
    file_enc = load_video_encoder("timm-test_resnet", str(f), [2, 3], 0, "cpu", "none")
    assert file_enc.info["state_sha256"] == enc.info["state_sha256"]


# ---- the Hugging Face path ----

def test_an_hf_video_model_from_a_save_pretrained_folder_records_id_revision_and_hashes(tmp_path):
    folder = tiny_videomae(tmp_path / "vmae")
    enc = load_video_encoder("hf-MCG-NJU--videomae-base", str(folder), [3], 0, "cpu", "none")
    (f,) = enc.embed(clips(2, 4, 32))
    assert tuple(f.shape) == (2, 64, 2, 2) and torch.isfinite(f).all()
    assert enc.info["hub_id"] == "MCG-NJU/videomae-base" and enc.info["hub_revision"] == "local folder"
    assert enc.info["weights_sha256"] == file_sha256(sorted(folder.glob("*.safetensors")))
    from affordtissue.encoders.weights import live_weights_sha256

    assert live_weights_sha256("hf-MCG-NJU--videomae-base", str(folder)) == enc.info["weights_sha256"]


def test_an_hf_text_model_is_mean_pooled_with_its_attention_mask(tmp_path):
    from affordtissue.encoders.text import load_text_encoder

    folder = tiny_bert(tmp_path / "bert", ["the hook will dissect tissue"])
    enc = load_text_encoder("hf-google-bert--bert-base-uncased", "", "cpu", weights=str(folder))
    a, b = enc.encode(["the hook will dissect tissue", "the hook"])
    assert a.shape == (32,) and np.isclose(np.linalg.norm(a), 1, atol=1e-5) and not np.allclose(a, b)
    assert np.allclose(enc.encode(["the hook"])[0], b, atol=1e-5)  # padding does not change the mean
    assert enc.info["hub_id"] == "google-bert/bert-base-uncased" and "masked mean" in enc.info["preprocessing"]


# ---- errors before any work ----

def test_a_misspelt_name_is_one_line_listing_what_exists():
    msg = one_line_error(ConfigError, lambda: validate(params_with(**{"vision_encoder.name": "efficientnet_lite9"})),
                         "unknown vision encoder 'efficientnet_lite9'")
    assert "timm-<timm architecture>" in msg and "efficientnet_lite0" in msg
    one_line_error(ConfigError, lambda: validate(with_store("timm-resnet5O", [2, 3])), "timm has no architecture 'resnet5O'")
    one_line_error(ConfigError, lambda: validate(params_with(**{"text_encoder.name": "minilmm"})),
                   "text_encoder.name = 'minilmm'.*hf-<org>--<repo>")
    one_line_error(ConfigError, lambda: validate(with_store("hf-a--b.c", [3], "hub@main")), "matches")


def test_a_stage_the_model_does_not_have_is_one_line_listing_its_stages(tmp_path):
    one_line_error(ConfigError, lambda: validate(with_store("timm-test_resnet", [2, 5])),
                   r"5 is not a stage of timm-test_resnet; choose from 0 \(stride 2\), 1 \(stride 4\), 2 .*4 \(stride 32\)")
    one_line_error(ConfigError, lambda: validate(with_store("timm-test_vit", [2, 3])), r"choose from 3 \(stride 16\)$")
    folder = tiny_videomae(tmp_path / "vmae")
    one_line_error(ConfigError, lambda: validate(with_store("hf-x--vmae", [2], str(folder))), r"choose from 3 \(stride 16\)")
    one_line_error(ConfigError, lambda: validate(with_store("hf-x--vmae", [3], "hub")), "hub@<commit")


def test_unreachable_hub_weights_offline_are_one_line_naming_the_fetch_command(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty"))
    monkeypatch.setenv("AFFORDTISSUE_OFFLINE", "1")
    validate(with_store("hf-nobody--nothing", [3], "hub@main"))  # stages unknown here: checked at embed
    for name, weights in (("hf-nobody--nothing", "hub@main"), ("timm-test_resnet", "hub"),
                          ("timm-vit_base_patch16_224", "hf://nobody/nothing/model.pth@main")):
        msg = one_line_error(EncoderWeightsMissing, lambda: check_weights(name, weights), "not in the Hugging Face cache")
        assert FETCH in msg, msg
    from affordtissue.encoders.text import load_text_encoder

    one_line_error(EncoderWeightsMissing, lambda: load_text_encoder("hf-nobody--nothing", "", weights="hub@main"), FETCH)


def test_presets_name_hub_ids_and_fail_offline_naming_the_fetch_command(tmp_path, monkeypatch):
    from test_pipeline import ROOT

    from affordtissue.config import apply_overrides, as_params
    from affordtissue.pipeline.exp_preset import load_preset
    from affordtissue.pipeline.fetch_weights import fetch, wanted

    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty"))
    monkeypatch.setenv("AFFORDTISSUE_OFFLINE", "1")
    from conftest import repo_params

    for name in ("endovit", "dinov2", "videomae"):
        _, preset = load_preset(name, ROOT)
        p = as_params(apply_overrides(repo_params(), preset))
        items = [i for i in wanted(p) if i["kind"] in ("timm", "hf")]
        assert items, name
        one_line_error(EncoderWeightsMissing, lambda: fetch(items[0]), FETCH)
        t = time.perf_counter()
        one_line_error(EncoderWeightsMissing, lambda: check_weights(p.vision_encoder.name,
                                                                     p.vision_encoder.weights_for(p.vision_encoder.name)), FETCH)
        assert time.perf_counter() - t < 5


def test_the_embed_video_stage_reads_only_its_own_encoders_weights_and_stages():
    """A new encoder's weights and stages entries leave every other store's DVC params as they were."""
    import yaml
    from test_pipeline import ROOT

    params = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]["embed_video"]["do"]["params"]
    assert "vision_encoder.weights.${item.encoder}" in params and "vision_encoder.stages.${item.encoder}" in params
    assert "vision_encoder.weights" not in params and "vision_encoder.stages" not in params
    json.dumps(params)


def _outs(proj) -> dict:
    """Each stage's recorded outputs in the project's dvc.lock."""
    import yaml

    return {k: v.get("outs") for k, v in yaml.safe_load((proj / "dvc.lock").read_text())["stages"].items()}


# ---- through DVC ----

@pytest.mark.slow
def test_backbones_by_name_embed_train_evaluate_and_predict_through_dvc(tiny_project, tmp_path):
    """A timm CNN, a timm ViT and a VideoMAE-style model as extra video stores (local weights), a
    BERT-style text encoder as an ablation variant's: one `dvc repro` on a copy of the tiny
    project embeds the new stores (and the existing one again, byte for byte: the weights folder
    changed), trains the main model on the timm CNN's store and every
    variant on its own; `affordtissue predict` runs the checkpoint live; and the predictor refuses
    a checkpoint whose encoder id, revision or weights hash differs from the live encoder's."""
    import copy

    import yaml
    import zarr
    from test_pipeline import dvc, ran_stages, run

    from affordtissue import cli
    from affordtissue.data.manifest import load_manifest
    from affordtissue.data.prompts import all_prompts
    from affordtissue.inference.predictor import AffordancePredictor, CheckpointMismatch
    from affordtissue.model.checkpoint import load_checkpoint, save_checkpoint

    proj = tiny_project.copy_to(tmp_path / "proj")
    w = proj / "data" / "weights"  # the embed stages' dependency: they refuse weights elsewhere
    p = yaml.safe_load((proj / "params.yaml").read_text())
    encoders = {"timm-test_resnet": (timm_file("test_resnet", w / "resnet.safetensors"), [2, 3]),
                "timm-test_vit": (timm_file("test_vit", w / "vit.pth"), [3]),
                "hf-tiny--videomae": (tiny_videomae(w / "videomae"), [3])}
    for name, (weights, stages) in encoders.items():
        p["stores"]["video"][f"{name}_clip"] = {"encoder": name, "context": "clip"}
        p["vision_encoder"]["weights"][name] = str(weights)
        p["vision_encoder"]["stages"][name] = stages
    bert = tiny_bert(w / "bert", all_prompts(p["text_encoder"]["template"], p["text_encoder"]["surgery"])[0])
    p["text_encoder"]["weights"] = {"hf-tiny--bert": str(bert)}
    p["vision_encoder"]["name"] = "timm-test_resnet"
    p["ablations"]["variants"] = {"vit": {"vision_encoder.name": "timm-test_vit"},
                                  "videomae": {"vision_encoder.name": "hf-tiny--videomae"},
                                  "bert": {"text_encoder.name": "hf-tiny--bert"}}
    (proj / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))
    lock_before = _outs(proj)
    t = time.perf_counter()
    log = run([dvc(), "repro", "train", "evaluate", "ablate"], proj)
    ran = ran_stages(log)
    assert {"embed_text", "train", "evaluate", "ablate@vit", "ablate@videomae", "ablate@bert",
            *(f"embed_video@{n}_clip" for n in encoders)} <= ran, log[-3000:]
    # new files in data/weights rerun the existing store too (one folder is every embed stage's
    # dependency); it comes out byte for byte the same
    assert lock_before["embed_video@efficientnet_lite0_clip"] == _outs(proj)["embed_video@efficientnet_lite0_clip"]
    seconds = time.perf_counter() - t

    attrs = dict(zarr.open_group(str(proj / "data/embeddings/video_hf-tiny--videomae_clip.zarr"), mode="r").attrs)
    assert attrs["hub_id"] == "tiny/videomae" and attrs["hub_revision"] == "local folder"
    assert attrs["weights_sha256"] == file_sha256(sorted((w / "videomae").glob("*.safetensors")))
    text = dict(zarr.open_group(str(proj / "data/embeddings/text/hf-tiny--bert.zarr"), mode="r").attrs)
    assert text["hub_id"] == "tiny/bert" and "masked mean" in text["preprocessing"]
    for variant in ("vit", "videomae", "bert"):
        m = json.loads((proj / f"metrics/ablations/{variant}.json").read_text())
        assert 0 <= m["mean"]["pck@0.1"] <= 1 and m["seeds"] == 1, m
    assert json.loads((proj / "metrics/full.json").read_text())["overall"]["n"] > 0

    ckpt = proj / "models/full/model.safetensors"
    ev = load_manifest(proj / "data/imported/manifest.csv", root=proj / "data/synthetic", own_files=True)[0]
    assert cli.main(["predict", "--checkpoint", str(ckpt), "--video", str(ev.video), "--tool", ev.tool,
                     "--action", ev.action, "--frames", "5", "--out", str(tmp_path / "out"), "--overlay", "none"]) == 0
    assert (tmp_path / "out" / "heatmaps.npy").exists()

    model, model_args, meta = load_checkpoint(ckpt)
    for key, value in (("hub_id", "other/model"), ("hub_revision", "f" * 40), ("weights_sha256", "0" * 64)):
        m = copy.deepcopy(meta)
        m["video_store"][key] = value
        save_checkpoint(tmp_path / "tampered.safetensors", model, model_args, m)
        with pytest.raises(CheckpointMismatch, match=f"vision {key}: live .*, checkpoint '{value}'"):
            AffordancePredictor.from_checkpoint(tmp_path / "tampered.safetensors")
    print(f"dvc repro of the new encoders: {seconds:.1f}s")
