# Pretrain a small CLIP on image-text pairs rendered from the project's pybullet scenes:
#   python src/pretrain.py                       (the shipped mini CLIP's recipe; writes into the run folder)
#   python src/pretrain.py out=src/groundgrasp/backbones/weights/mini_clip.safetensors   (replace the bundled file)
#   python src/pretrain.py pretrain=smoke        (a few steps of the same pipeline)
defaults:
  - _self_
  - paths: default
  - pretrain: mini

out: ${paths.output_dir}/${pretrain.arch}_clip.safetensors
progress: true

hydra:
  run:
    dir: ${paths.log_dir}/pretrain/runs/${now:%Y-%m-%d_%H-%M-%S-%f}_${pretrain.arch}
  job:
    chdir: false
