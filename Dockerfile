# CPU image: docker build -t groundgrasp . && docker run --rm groundgrasp python src/train.py experiment=quickstart
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends git libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /workspace/groundgrasp
COPY pyproject.toml README.md ./
COPY src ./src
COPY conf ./conf
COPY tests ./tests
COPY benchmarks ./benchmarks
COPY data/README.md ./data/README.md
RUN pip install --no-cache-dir torch torchvision --index-url https://download.pytorch.org/whl/cpu \
 && pip install --no-cache-dir -e ".[dev,loggers]"
# Mount CLIP weights at /root/.cache/clip and datasets at /workspace/groundgrasp/data
CMD ["python", "src/train.py", "experiment=quickstart"]
