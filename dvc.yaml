# The AffordTissue pipeline (docs/design.md section 2). dvc.yaml owns every path; each stage lists
# exactly the params it reads, and every file of the package it runs (tests/test_dvc_deps.py
# checks the list against the imports). `device` is read by every stage but is not a dependency:
# CPU and CUDA give the same results up to float tolerance.
# `dvc artifacts get <repo> decoder` fetches the trained decoder from the repository's DVC
# remote, at a version an annotated git tag names (`git tag -a decoder@v1.0.0 -m ...`).
artifacts:
  decoder:
    path: models/full/model.safetensors
    type: model
    desc: the trained AffordTissue decoder (${decoder}) over frozen ${text_encoder.name} text and ${vision_encoder.name}
      video encoders; their stores and settings are in the checkpoint's metadata
    labels:
    - text-${text_encoder.name}
    - vision-${vision_encoder.name}
    - decoder-${decoder}

stages:
  synthesize:
    # The embedded benchmark, written as the AffordTissue contract (index.csv, clips/, videos/);
    # with another data.source it renders nothing.
    cmd: python stages/synthesize.py --params params.yaml --out data/synthetic
    deps:
    - stages/synthesize.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/importers/__init__.py
    - src/affordtissue/data/importers/contract.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/video.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/synthesize.py
    - src/affordtissue/synth/__init__.py
    - src/affordtissue/synth/anatomy.py
    - src/affordtissue/synth/dataset.py
    - src/affordtissue/synth/render.py
    - src/affordtissue/synth/scene.py
    - src/affordtissue/synth/tools.py
    params:
    - synth
    - data.source
    outs:
    - data/synthetic

  import:
    # data.source read from data.input under data.root into the manifest decode reads.
    cmd: python stages/import.py --params params.yaml --out data/imported --figures reports/figures
    deps:
    - ${data.root}
    - ${data.input}
    - stages/import.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/importers/__init__.py
    - src/affordtissue/data/importers/cholect50.py
    - src/affordtissue/data/importers/contract.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/evaluation/__init__.py
    - src/affordtissue/evaluation/contact.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/video.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/ingest.py
    params:
    - data
    - importer
    - split
    - decode.missing_frames
    outs:
    - data/imported
    plots:
    - reports/figures/contact_sheet.png:
        cache: false

  veers:
    # The safety monitor's veering clips (synth.monitor_demo.write_veers), scored by evaluate.
    cmd: python stages/veers.py --params params.yaml --out data/veers
    deps:
    - stages/veers.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/compat.py
    - src/affordtissue/data/importers/__init__.py
    - src/affordtissue/data/importers/contract.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/data/prompts.py
    - src/affordtissue/data/regions.py
    - src/affordtissue/data/sampling.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/encoders/__init__.py
    - src/affordtissue/encoders/common.py
    - src/affordtissue/encoders/frame.py
    - src/affordtissue/encoders/hf.py
    - src/affordtissue/encoders/pixels.py
    - src/affordtissue/encoders/text.py
    - src/affordtissue/encoders/timmnet.py
    - src/affordtissue/encoders/torchvideo.py
    - src/affordtissue/encoders/video.py
    - src/affordtissue/encoders/weights.py
    - src/affordtissue/evaluation/__init__.py
    - src/affordtissue/evaluation/figures.py
    - src/affordtissue/inference/__init__.py
    - src/affordtissue/inference/predictor.py
    - src/affordtissue/inference/safety.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/amp.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/video.py
    - src/affordtissue/model/__init__.py
    - src/affordtissue/model/checkpoint.py
    - src/affordtissue/model/decoders.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/veers.py
    - src/affordtissue/synth/__init__.py
    - src/affordtissue/synth/anatomy.py
    - src/affordtissue/synth/dataset.py
    - src/affordtissue/synth/monitor_demo.py
    - src/affordtissue/synth/render.py
    - src/affordtissue/synth/scene.py
    - src/affordtissue/synth/tools.py
    params:
    - synth
    - data.source
    outs:
    - data/veers

  decode:
    cmd: python stages/decode.py --params params.yaml --manifest data/imported/manifest.csv --out data/decoded/samples.h5
    deps:
    - ${data.root}
    - data/imported
    - stages/decode.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/augment.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/data/samples.py
    - src/affordtissue/data/sampling.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/prefetch.py
    - src/affordtissue/io/video.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/decode.py
    params:
    - data.root
    - split
    - clip
    - sampling
    - augment
    - decode
    outs:
    - data/decoded/samples.h5

  embed_text:
    # One store per text encoder the params need (the main model's and every ablation's): derived
    # from params, so `dvc exp run -S text_encoder.name=siglip2` builds the store it trains on.
    # persist: current stores are kept and verified, not re-encoded. data/weights holds every
    # weights file or folder the params name (--weights-dir refuses one elsewhere): DVC sees it change.
    cmd: python stages/embed_text.py --params params.yaml --out-dir data/embeddings/text --weights-dir data/weights
    deps:
    - data/weights
    - stages/embed_text.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/augment.py
    - src/affordtissue/data/compat.py
    - src/affordtissue/data/prompts.py
    - src/affordtissue/data/samples.py
    - src/affordtissue/data/store_build.py
    - src/affordtissue/data/stores.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/encoders/__init__.py
    - src/affordtissue/encoders/common.py
    - src/affordtissue/encoders/frame.py
    - src/affordtissue/encoders/hf.py
    - src/affordtissue/encoders/pixels.py
    - src/affordtissue/encoders/text.py
    - src/affordtissue/encoders/timmnet.py
    - src/affordtissue/encoders/torchvideo.py
    - src/affordtissue/encoders/video.py
    - src/affordtissue/encoders/weights.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/amp.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/distributed.py
    - src/affordtissue/io/heap.py
    - src/affordtissue/io/lock.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/embed.py
    params:
    - text_encoder
    - ablations
    outs:
    - data/embeddings/text:
        persist: true

  embed_video:
    # One store per stores.video entry; data/weights as for embed_text (a changed file there reruns
    # every video store, since DVC cannot name one entry's weights file per stage).
    foreach: ${stores.video}
    do:
      cmd: >-
        ${embed.launcher} stages/embed_video.py --params params.yaml --samples data/decoded/samples.h5
        --encoder ${item.encoder} --context ${item.context} --out data/embeddings/video_${key}.zarr
        --weights-dir data/weights
      deps:
      - data/weights
      - data/decoded/samples.h5
      - stages/embed_video.py
      - src/affordtissue/__init__.py
      - src/affordtissue/cli.py
      - src/affordtissue/config.py
      - src/affordtissue/constants.py
      - src/affordtissue/data/__init__.py
      - src/affordtissue/data/augment.py
      - src/affordtissue/data/compat.py
      - src/affordtissue/data/prompts.py
      - src/affordtissue/data/samples.py
      - src/affordtissue/data/store_build.py
      - src/affordtissue/data/stores.py
      - src/affordtissue/data/targets.py
      - src/affordtissue/encoders/__init__.py
      - src/affordtissue/encoders/common.py
      - src/affordtissue/encoders/frame.py
      - src/affordtissue/encoders/hf.py
      - src/affordtissue/encoders/pixels.py
      - src/affordtissue/encoders/text.py
      - src/affordtissue/encoders/timmnet.py
      - src/affordtissue/encoders/torchvideo.py
      - src/affordtissue/encoders/video.py
      - src/affordtissue/encoders/weights.py
      - src/affordtissue/io/__init__.py
      - src/affordtissue/io/amp.py
      - src/affordtissue/io/cores.py
      - src/affordtissue/io/distributed.py
      - src/affordtissue/io/heap.py
      - src/affordtissue/io/lock.py
      - src/affordtissue/pipeline/__init__.py
      - src/affordtissue/pipeline/embed.py
      # This store's own weights and stages: adding an encoder leaves the other stores cached.
      params:
      - clip
      - vision_encoder.weights.${item.encoder}
      - vision_encoder.seed
      - vision_encoder.stages.${item.encoder}
      - vision_encoder.batch_size
      - vision_encoder.amp
      outs:
      - data/embeddings/video_${key}.zarr

  train:
    cmd: >-
      python stages/train.py --params params.yaml --samples data/decoded/samples.h5
      --stores data/embeddings --out models/full/model.safetensors --live dvclive/train
    deps:
    - data/decoded/samples.h5
    - data/embeddings/text/${text_encoder.name}.zarr
    - data/embeddings/video_${vision_encoder.name}_${vision_encoder.context}.zarr
    - stages/train.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/augment.py
    - src/affordtissue/data/cache.py
    - src/affordtissue/data/compat.py
    - src/affordtissue/data/prompts.py
    - src/affordtissue/data/regions.py
    - src/affordtissue/data/samples.py
    - src/affordtissue/data/stores.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/encoders/__init__.py
    - src/affordtissue/encoders/weights.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/amp.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/heap.py
    - src/affordtissue/io/prefetch.py
    - src/affordtissue/model/__init__.py
    - src/affordtissue/model/checkpoint.py
    - src/affordtissue/model/decoders.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/train.py
    params:
    - decoder
    - clip
    - text_encoder.name
    - vision_encoder
    - prompt
    - targets
    - model
    - loss
    - train
    - eval.threshold
    - eval.threshold_mode
    - cache
    outs:
    - models/full/model.safetensors
    metrics:
    - dvclive/train/metrics.json:
        cache: false
    plots:
    - dvclive/train/plots/metrics:
        x: step
        cache: false

  evaluate:
    cmd: >-
      python stages/evaluate.py --params params.yaml --samples data/decoded/samples.h5
      --stores data/embeddings --manifest data/imported/manifest.csv --checkpoint models/full/model.safetensors
      --out metrics/full.json --frames-out metrics/full_frames.csv --curve-out metrics/pck_by_time.csv
      --predictions data/predictions/full.npz --figure reports/figures/predictions.png
    deps:
    - models/full/model.safetensors
    - data/imported
    - ${data.root}
    - data/decoded/samples.h5
    - data/embeddings/text/${text_encoder.name}.zarr
    - data/embeddings/video_${vision_encoder.name}_${vision_encoder.context}.zarr
    - stages/evaluate.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/augment.py
    - src/affordtissue/data/cache.py
    - src/affordtissue/data/compat.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/data/prompts.py
    - src/affordtissue/data/regions.py
    - src/affordtissue/data/samples.py
    - src/affordtissue/data/stores.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/encoders/__init__.py
    - src/affordtissue/encoders/weights.py
    - src/affordtissue/evaluation/__init__.py
    - src/affordtissue/evaluation/figures.py
    - src/affordtissue/evaluation/metrics.py
    - src/affordtissue/evaluation/scoring.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/heap.py
    - src/affordtissue/io/prefetch.py
    - src/affordtissue/io/tables.py
    - src/affordtissue/io/video.py
    - src/affordtissue/model/__init__.py
    - src/affordtissue/model/checkpoint.py
    - src/affordtissue/model/decoders.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/evaluate.py
    params:
    - data.root
    - decode.missing_frames
    - decoder
    - clip
    - text_encoder.name
    - vision_encoder
    - prompt
    - targets
    - model
    - train
    - eval
    - cache
    outs:
    - data/predictions/full.npz
    - metrics/full_frames.csv:
        cache: false
    metrics:
    - metrics/full.json:
        cache: false
    plots:
    - metrics/pck_by_time.csv:
        x: s_before_onset
        y: pck_0_1
        template: linear
        cache: false
    - reports/figures/predictions.png:
        cache: false


  monitor:
    # The safety monitor scored on evaluate's test events and the veering clips, the checkpoint's
    # predictor run live on the videos (the encoders' code is this stage's, not evaluate's).
    cmd: >-
      python stages/monitor.py --params params.yaml --manifest data/imported/manifest.csv
      --checkpoint models/full/model.safetensors --frames metrics/full_frames.csv --veers data/veers/veers.json
      --out metrics/monitor.json --events-out metrics/monitor_events.json
    deps:
    - models/full/model.safetensors
    - metrics/full_frames.csv
    - data/imported
    - ${data.root}
    - data/veers
    - stages/monitor.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/compat.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/data/prompts.py
    - src/affordtissue/data/regions.py
    - src/affordtissue/data/sampling.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/encoders/__init__.py
    - src/affordtissue/encoders/common.py
    - src/affordtissue/encoders/frame.py
    - src/affordtissue/encoders/hf.py
    - src/affordtissue/encoders/pixels.py
    - src/affordtissue/encoders/text.py
    - src/affordtissue/encoders/timmnet.py
    - src/affordtissue/encoders/torchvideo.py
    - src/affordtissue/encoders/video.py
    - src/affordtissue/encoders/weights.py
    - src/affordtissue/inference/__init__.py
    - src/affordtissue/inference/monitor_score.py
    - src/affordtissue/inference/predictor.py
    - src/affordtissue/inference/safety.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/amp.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/video.py
    - src/affordtissue/model/__init__.py
    - src/affordtissue/model/checkpoint.py
    - src/affordtissue/model/decoders.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/monitor.py
    params:
    - data.root
    - decode.missing_frames
    - decoder
    - clip
    - text_encoder.name
    - vision_encoder
    - prompt
    - targets
    - model
    - train
    - eval
    - cache
    outs:
    - metrics/monitor_events.json:
        cache: false
    metrics:
    - metrics/monitor.json:
        cache: false

  baselines:
    # Per-frame records of both priors (baselines_frames.csv): the report's paired event bootstrap.
    cmd: >-
      python stages/baselines.py --params params.yaml --samples data/decoded/samples.h5 --out metrics/baselines.json
      --frames-out metrics/baselines_frames.csv
    deps:
    - data/decoded/samples.h5
    - stages/baselines.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/augment.py
    - src/affordtissue/data/regions.py
    - src/affordtissue/data/samples.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/evaluation/__init__.py
    - src/affordtissue/evaluation/baselines.py
    - src/affordtissue/evaluation/metrics.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/tables.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/baselines.py
    params:
    - targets
    - eval
    outs:
    - metrics/baselines_frames.csv:
        cache: false
    metrics:
    - metrics/baselines.json:
        cache: false

  ablate:
    foreach: ${ablations.variants}
    do:
      cmd: >-
        python stages/ablate.py --params params.yaml --variant ${key} --samples data/decoded/samples.h5
        --stores data/embeddings --out metrics/ablations/${key}.json --runs-out metrics/ablation_runs/${key}.json
      deps:
      - data/decoded/samples.h5
      - data/embeddings
      - stages/ablate.py
      - src/affordtissue/__init__.py
      - src/affordtissue/cli.py
      - src/affordtissue/config.py
      - src/affordtissue/constants.py
      - src/affordtissue/data/__init__.py
      - src/affordtissue/data/augment.py
      - src/affordtissue/data/cache.py
      - src/affordtissue/data/compat.py
      - src/affordtissue/data/prompts.py
      - src/affordtissue/data/regions.py
      - src/affordtissue/data/samples.py
      - src/affordtissue/data/stores.py
      - src/affordtissue/data/targets.py
      - src/affordtissue/encoders/__init__.py
      - src/affordtissue/encoders/weights.py
      - src/affordtissue/evaluation/__init__.py
      - src/affordtissue/evaluation/metrics.py
      - src/affordtissue/evaluation/scoring.py
      - src/affordtissue/io/__init__.py
      - src/affordtissue/io/amp.py
      - src/affordtissue/io/atomic.py
      - src/affordtissue/io/cores.py
      - src/affordtissue/io/distributed.py
      - src/affordtissue/io/heap.py
      - src/affordtissue/io/prefetch.py
      - src/affordtissue/model/__init__.py
      - src/affordtissue/model/checkpoint.py
      - src/affordtissue/model/decoders.py
      - src/affordtissue/pipeline/__init__.py
      - src/affordtissue/pipeline/ablate.py
      - src/affordtissue/pipeline/train.py
      params:
      - ablations.base
      - ablations.seeds
      - ablations.variants.${key}
      - clip
      - vision_encoder.weights
      - vision_encoder.seed
      - vision_encoder.stages
      - targets
      - model
      - loss
      - train.epochs
      - train.batch_size
      - train.lr
      - train.weight_decay
      - train.warmup_epochs
      - train.select_metric
      - train.amp
      - eval
      - cache
      outs:
      - metrics/ablation_runs/${key}.json:
          cache: false
      metrics:
      - metrics/ablations/${key}.json:
          cache: false

  report:
    # --html: the self-contained page, with strips of test events that run the checkpoint's
    # predictor and the safety monitor live on the manifest's videos.
    cmd: >-
      python stages/report.py --params params.yaml --metrics metrics --figures reports/figures
      --results reports/results.md --ablations reports/ablations.md --chart reports/ablations.csv
      --html reports/index.html --checkpoint models/full/model.safetensors --manifest data/imported/manifest.csv
      --frames metrics/full_frames.csv --strip-events 4 --strip-frames 6
    deps:
    - metrics/full.json
    - metrics/full_frames.csv
    - metrics/baselines.json
    - metrics/baselines_frames.csv
    - metrics/ablations
    - metrics/ablation_runs
    - metrics/external
    - models/full/model.safetensors
    - data/imported
    - ${data.root}
    - reports/figures/contact_sheet.png
    - reports/figures/predictions.png
    - stages/report.py
    - src/affordtissue/__init__.py
    - src/affordtissue/cli.py
    - src/affordtissue/config.py
    - src/affordtissue/constants.py
    - src/affordtissue/data/__init__.py
    - src/affordtissue/data/compat.py
    - src/affordtissue/data/manifest.py
    - src/affordtissue/data/prompts.py
    - src/affordtissue/data/regions.py
    - src/affordtissue/data/sampling.py
    - src/affordtissue/data/targets.py
    - src/affordtissue/encoders/__init__.py
    - src/affordtissue/encoders/common.py
    - src/affordtissue/encoders/frame.py
    - src/affordtissue/encoders/hf.py
    - src/affordtissue/encoders/pixels.py
    - src/affordtissue/encoders/text.py
    - src/affordtissue/encoders/timmnet.py
    - src/affordtissue/encoders/torchvideo.py
    - src/affordtissue/encoders/video.py
    - src/affordtissue/encoders/weights.py
    - src/affordtissue/evaluation/__init__.py
    - src/affordtissue/evaluation/figures.py
    - src/affordtissue/evaluation/html.py
    - src/affordtissue/evaluation/intervals.py
    - src/affordtissue/evaluation/report.py
    - src/affordtissue/inference/__init__.py
    - src/affordtissue/inference/monitor_score.py
    - src/affordtissue/inference/predictor.py
    - src/affordtissue/inference/safety.py
    - src/affordtissue/inference/strips.py
    - src/affordtissue/io/__init__.py
    - src/affordtissue/io/amp.py
    - src/affordtissue/io/atomic.py
    - src/affordtissue/io/cores.py
    - src/affordtissue/io/video.py
    - src/affordtissue/model/__init__.py
    - src/affordtissue/model/checkpoint.py
    - src/affordtissue/model/decoders.py
    - src/affordtissue/pipeline/__init__.py
    - src/affordtissue/pipeline/report.py
    params:
    - ablations
    - data.root
    outs:
    - reports/results.md:
        cache: false
    - reports/ablations.md:
        cache: false
    - reports/index.html:
        cache: false
    plots:
    - reports/ablations.csv:
        x: pck_0_1
        y: variant
        template: bar_horizontal
        cache: false
