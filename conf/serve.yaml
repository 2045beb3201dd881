# The HTTP service: python src/serve.py ckpt=artifacts/etrg_r50            (one model)
#                   python src/serve.py 'ckpt=[artifacts/etog_r50,artifacts/etrg_r50]'
# POST /predict, GET /health, GET /models (see README "Serving"). SIGTERM finishes what is in flight.
defaults:
  - _self_
  - override hydra/job_logging: stdout

ckpt: null           # an artifact folder, a hub id or a groundgrasp .ckpt, or a list of them
names: null          # a name per ckpt (default: the folder's or file's name)
weights: auto        # CLIP weights: auto (those each model was trained on), openai, a file, or null
device: cpu
threads: null
precision: fp32      # fp32 or bf16
channels_last: false
threshold: 0.35
top_k: 5
grasps_on_predicted_mask: null  # ETRG-A: rank grasps by quality x the mask's probability (true), by quality alone as
                                # the release (false); null: as the checkpoint's run evaluated (false if it records nothing)
host: 127.0.0.1      # loopback by default: put a reverse proxy in front to expose it
port: 8000
graceful_s: 30       # on SIGTERM, how long requests in flight may take to finish
limits:
  max_body_bytes: 33554432   # 32 MiB
  max_pixels: 16777216       # 4096 x 4096
  max_sentences: 16
  max_sentence_chars: 512
  timeout_s: 30
  max_batch: 16              # sentences per forward pass (concurrent requests are batched)
  max_wait_ms: 10            # how long a request waits for others to share its forward pass
  trim_memory: true          # return freed memory to the OS after each batch (glibc): RSS stays flat

hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
