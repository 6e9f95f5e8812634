"""Frozen pretrained encoders whose weights install offline from PyPI.

- :class:`LanguageEncoder`: all-MiniLM-L6-v2, one 384-d unit-norm embedding per instruction.
- :class:`VisionEncoder`: EfficientNet-Lite0 (ImageNet), per camera image either 16 spatial
  tokens of 1280-d (128×128 input) or one pooled 1280-d vector; torch or onnxruntime.

Each has an ``identity`` string that changes whenever its outputs could, for cache keys.
"""

from t2s.models.encoders.language import LanguageEncoder
from t2s.models.encoders.vision import VisionEncoder

__all__ = ["LanguageEncoder", "VisionEncoder"]
