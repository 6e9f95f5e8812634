"""LIBERO's training-time image augmentation, applied before the frozen encoder.

LIBERO's policies see every training image shifted and colour-jittered
(``libero/lifelong/models/modules/data_augmentation.py``: ``TranslationAug`` pads by
translation/2 = 2 px, replicating the border, and crops a random 128×128 window back;
``ImgColorJitterAug`` is torchvision's ``ColorJitter(0.3, 0.3, 0.3, 0.3)``, applied with
probability 0.95). Our encoder is frozen and its features are cached, so the augmentation
cannot happen inside the training step: the feature cache stores a few augmented views of
every frame (``t2s features build --views N``) and training draws one of them, or the clean
frame, per sample (``train.feature_views``).

Deviations, each forced by caching or by the libraries installed: the views are a fixed
sample of N augmentations per frame rather than a fresh one every epoch; each image gets
its own draw (torchvision's jitter draws once per batch); the four jitters run in a fixed
order (brightness, contrast, saturation, hue) with OpenCV's 8-bit hue circle, where
torchvision shuffles the order per call. Every view is augmented: the clean frame is the
cache's ordinary array, drawn as one view among N + 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# OpenCV's 8-bit HSV stores hue in [0, 180).
HUE_CIRCLE = 180


@dataclass(frozen=True)
class ViewAugmentation:
    """LIBERO's augmentation settings (its lifelong configs' defaults)."""

    translation: int = 4  # total: the image is padded by translation // 2 on every side
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.3

    @property
    def identity(self) -> str:
        """Part of the feature cache's key: another augmentation is another cache."""
        return (f"libero-aug|translate{self.translation}|brightness{self.brightness:g}|contrast{self.contrast:g}"
                f"|saturation{self.saturation:g}|hue{self.hue:g}|opencv=={cv2.__version__}")

    def __call__(self, images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Augmented copies of ``(N, H, W, 3)`` uint8 RGB images, each with its own draw."""
        return np.stack([self._jitter(self._shift(image, rng), rng) for image in images])

    def _shift(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        pad = self.translation // 2
        if pad == 0:
            return image
        padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        top, left = rng.integers(0, 2 * pad + 1, size=2)
        return padded[top : top + image.shape[0], left : left + image.shape[1]]

    def _jitter(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = image.astype(np.float32)
        x = x * rng.uniform(1 - self.brightness, 1 + self.brightness)
        gray_mean = _gray(np.clip(x, 0, 255)).mean()
        x = (np.clip(x, 0, 255) - gray_mean) * rng.uniform(1 - self.contrast, 1 + self.contrast) + gray_mean
        x = np.clip(x, 0, 255)
        gray = _gray(x)[..., None]
        x = np.clip((x - gray) * rng.uniform(1 - self.saturation, 1 + self.saturation) + gray, 0, 255)
        x = x.round().astype(np.uint8)
        if not self.hue:
            return x
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
        shift = int(round(rng.uniform(-self.hue, self.hue) * HUE_CIRCLE))
        hsv[..., 0] = (hsv[..., 0].astype(np.int32) + shift) % HUE_CIRCLE
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def _gray(rgb: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma, as torchvision's ``rgb_to_grayscale``."""
    return rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
