# Predictions for one image: python src/predict.py ckpt=ARTIFACT_OR_CKPT image=scene.png text="the red mug" [depth=depth.png]
# Several sentences run as one batch: text='[the red mug,the apple on the left]'
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no predict.log in the current folder

ckpt: ???            # an artifact folder, a hub id (user/name), a groundgrasp Lightning .ckpt, or an exported .onnx / .pt2
image: ???           # an RGB image file
text: ???            # a sentence or a list of sentences
depth: null          # a depth image (uint16 millimetres or float metres), same size as the image (ETRG models)
weights: auto        # CLIP weights: auto (those the model was trained on), openai, a file, or null (random)
out: predictions     # folder for <image stem>.png (overlay) and <image stem>.json
precision: fp32      # fp32 or bf16 (PyTorch autocast; on backend=openvino, OpenVINO's bf16 kernels)
channels_last: false
backend: torch       # torch, onnxruntime, openvino or aoti (a .onnx ckpt runs on onnxruntime unless openvino; a .pt2 on aoti)
threshold: 0.35      # mask probability threshold
top_k: 5             # grasps per sentence (ETRG-A)
grasps_on_predicted_mask: null  # ETRG-A: rank grasps by quality x the mask's probability (true), by quality alone as
                                # the release (false); null: as the checkpoint's run evaluated (false if it records nothing)
device: cpu
threads: null

hydra:
  output_subdir: null     # no .hydra folder or run directory: this command writes only `out`
  run:
    dir: .
  job:
    chdir: false
