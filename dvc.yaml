# The AffordTissue pipeline (docs/design.md section 2). dvc.yaml owns every path; each stage lists
# exactly the params it reads. `device` is read by every stage but is not a dependency: CPU and
# CUDA give the same results up to float tolerance.
stages:
  synthesize:
    cmd: python stages/synthesize.py --params params.yaml --out data/synthetic 
      --figures reports/figures
    deps:
    - src/affordtissue/synth
    params:
    - synth
    - data.source
    outs:
    - data/synthetic
    - reports/figures/contact_sheet.png:
        cache: false

  decode:
    cmd: python stages/decode.py --params params.yaml --manifest 
      ${data.manifest} --out data/decoded/samples.h5
    deps:
    - ${data.root}
    - src/affordtissue/decode.py
    - src/affordtissue/video_io.py
    - src/affordtissue/augment.py
    params:
    - data.manifest
    - split
    - clip
    - sampling
    - augment
    - decode
    outs:
    - data/decoded/samples.h5

  embed_text:
    foreach: ${stores.text}
    do:
      cmd: python stages/embed_text.py --params params.yaml --encoder ${item} 
        --out data/embeddings/text_${item}.zarr
      deps:
      - src/affordtissue/encoders/text.py
      params:
      - text_encoder.siglip2_model
      - text_encoder.surgery
      - text_encoder.template
      outs:
      - data/embeddings/text_${item}.zarr

  embed_video:
    foreach: ${stores.video}
    do:
      cmd: >-
        python stages/embed_video.py --params params.yaml --samples data/decoded/samples.h5
        --encoder ${item.encoder} --context ${item.context} --out data/embeddings/video_${key}.zarr
      deps:
      - data/decoded/samples.h5
      - src/affordtissue/encoders/video.py
      params:
      - vision_encoder.weights
      - vision_encoder.seed
      - vision_encoder.stages
      - vision_encoder.amp
      outs:
      - data/embeddings/video_${key}.zarr

  train:
    cmd: >-
      python stages/train.py --params params.yaml --samples data/decoded/samples.h5
      --stores data/embeddings --out models/full/model.safetensors --live dvclive/train
    deps:
    - data/decoded/samples.h5
    - data/embeddings/text_${text_encoder.name}.zarr
    - data/embeddings/video_${vision_encoder.name}_${vision_encoder.context}.zarr
    - src/affordtissue/models.py
    - src/affordtissue/train.py
    params:
    - decoder
    - text_encoder.name
    - vision_encoder.name
    - vision_encoder.context
    - prompt
    - targets
    - model
    - loss
    - train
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
      --stores data/embeddings --manifest ${data.manifest} --checkpoint models/full/model.safetensors
      --out metrics/full.json --frames-out metrics/full_frames.csv
      --predictions data/predictions/full.npz --figure reports/figures/predictions.png
    deps:
    - models/full/model.safetensors
    - data/decoded/samples.h5
    - data/embeddings/text_${text_encoder.name}.zarr
    - data/embeddings/video_${vision_encoder.name}_${vision_encoder.context}.zarr
    - src/affordtissue/evaluate.py
    - src/affordtissue/metrics.py
    params:
    - text_encoder.name
    - vision_encoder.name
    - vision_encoder.context
    - prompt
    - targets
    - eval
    outs:
    - data/predictions/full.npz
    - reports/figures/predictions.png:
        cache: false
    metrics:
    - metrics/full.json:
        cache: false
    plots:
    - metrics/full_frames.csv:
        x: s_before_onset
        y: pck@0.1
        template: scatter
        cache: false

  baselines:
    cmd: python stages/baselines.py --params params.yaml --samples 
      data/decoded/samples.h5 --out metrics/baselines.json
    deps:
    - data/decoded/samples.h5
    - src/affordtissue/baselines.py
    - src/affordtissue/metrics.py
    params:
    - targets
    - eval
    metrics:
    - metrics/baselines.json:
        cache: false

  ablate:
    foreach: ${ablations.variants}
    do:
      cmd: >-
        python stages/ablate.py --params params.yaml --variant ${key} --samples data/decoded/samples.h5
        --stores data/embeddings --out metrics/ablations/${key}.json
      deps:
      - data/decoded/samples.h5
      - data/embeddings
      - src/affordtissue/models.py
      - src/affordtissue/train.py
      - src/affordtissue/ablate.py
      - src/affordtissue/evaluate.py
      - src/affordtissue/metrics.py
      params:
      - ablations.base
      - ablations.seeds
      - ablations.variants.${key}
      - targets
      - model
      - loss
      - train.epochs
      - train.batch_size
      - train.lr
      - train.weight_decay
      - train.warmup_epochs
      - train.select_metric
      - eval
      metrics:
      - metrics/ablations/${key}.json:
          cache: false

  report:
    cmd: >-
      python stages/report.py --params params.yaml --metrics metrics --figures reports/figures
      --results reports/results.md --ablations reports/ablations.md
    deps:
    - metrics/full.json
    - metrics/baselines.json
    - metrics/ablations
    - src/affordtissue/report.py
    params:
    - ablations
    outs:
    - reports/results.md:
        cache: false
    - reports/ablations.md:
        cache: false
metrics:
- dvclive/train/metrics.json
plots:
- dvclive/train/plots/metrics:
    x: step
