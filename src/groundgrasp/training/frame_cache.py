"""`frame_cache_mb`: keep the frozen CLIP's sentence-independent image features per image.

With the CLIP frozen, the start of its image path (ResNet: stem, layer1, layer2; ViT: patches
and the blocks before the first fusion; `encode_image`) never sees the sentence and never trains,
and the datasets read from disk (RefCOCO-style, OCID-VLG) letterbox each image the same way every
time, without augmentation. So an image seen again (another sentence, another epoch, validation
after validation) gives the same features: they are computed once and reused, and only the
sentence-dependent rest of the model runs. On the ETOG quickstart that start is about a tenth of
a training step (cached steps 0.91x, benchmarks/bench_training_frame_cache.py).

The features of a batch's new images are computed together, as the model would compute them,
and on the CPUs measured a convolution's output for one image does not depend on the others in
its batch, so a cached run gives the same numbers as an uncached one (tests/test_frame_cache.py
checks it). The cache stops adding images once it holds `max_bytes`; it is never written to
checkpoints (a resumed run fills it again).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch


class ImageFeatureCache:
    """Image key (its file path) -> its `encode_image` features, up to `max_bytes` in all."""

    def __init__(self, max_bytes: int):
        if max_bytes <= 0:
            raise ValueError(f"frame_cache_mb must be > 0 to build a cache, got {max_bytes / 2**20:g} MiB")
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self._features: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self._features)

    def features(self, keys: Sequence[str], images: torch.Tensor, encode: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """The batch's features in order: cached ones reused, the rest computed in one call of
        `encode` (on those images only) and kept while the budget lasts."""
        if len(keys) != images.shape[0]:
            raise ValueError(f"frame cache: {len(keys)} image keys for a batch of {images.shape[0]} images")
        missing = [i for i, k in enumerate(keys) if k not in self._features]
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        fresh: dict[int, torch.Tensor] = {}
        if missing:
            with torch.no_grad():
                computed = encode(images[missing] if len(missing) < len(keys) else images)
            for row, i in enumerate(missing):
                fresh[i] = computed[row]
                size = computed[row].numel() * computed.element_size()
                if keys[i] not in self._features and self.bytes + size <= self.max_bytes:
                    self._features[keys[i]] = computed[row].clone()  # a copy: the batch is not kept alive
                    self.bytes += size
            if len(missing) == len(keys):
                return computed
        out = torch.stack([fresh[i] if i in fresh else self._features[k] for i, k in enumerate(keys)])
        if images.dim() == 4 and images.is_contiguous(memory_format=torch.channels_last) and out.dim() == 4:
            out = out.contiguous(memory_format=torch.channels_last)  # as the model's own output is
        return out

    def summary(self) -> str:
        seen = self.hits + self.misses
        rate = 100.0 * self.hits / seen if seen else 0.0
        return (f"frame cache: {len(self)} images, {self.bytes / 2**20:.0f} of {self.max_bytes / 2**20:.0f} MiB, "
                f"{self.hits:,} of {seen:,} lookups reused ({rate:.1f}%)")
