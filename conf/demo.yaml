# The Gradio demo: python src/demo.py ckpt=artifacts/quickstart_rgs      (or a list: 'ckpt=[a,b]')
# Without ckpt it starts and says how to get a model.
defaults:
  - _self_
  - override hydra/job_logging: stdout

ckpt: null           # an artifact folder, a hub id or a groundgrasp .ckpt, or a list of them
names: null          # a name per ckpt (default: the folder's or file's name)
weights: auto        # CLIP weights: auto (those each model was trained on), openai, a file, or null
device: cpu
threads: null
threshold: 0.35
top_k: 5
grasps_on_predicted_mask: null  # ETRG-A: rank grasps by quality x the mask's probability (true), by quality alone as
                                # the release (false); null: as the checkpoint's run evaluated (false if it records nothing)
host: 127.0.0.1
port: 7860
share: false         # true: a public gradio.live link
examples: true       # render a few synthetic OCID-VLG scenes (once, cached) as examples
examples_dir: ${oc.env:HOME}/.cache/groundgrasp/demo_examples

hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
