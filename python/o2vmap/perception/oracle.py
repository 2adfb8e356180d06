"""Simulated language features from ground truth, for measuring fusion only (outputs say they are simulated).

A mask's feature is the mix of the sentence embeddings of the ground-truth classes under it, weighted by their
pixel share in the mask, plus Gaussian noise scaled by how little of the dominant object is visible in the
mask (``noise * (1 - visible share)``), then normalised. Pixels of no named class count as the class
``config.background_phrase`` ("background"), as a real embedder gives floor and wall masks features of their
own (None: they get no share and background-only masks cast no vote). Text queries use the same sentence model,
so a query for a class scores highest on masks of that class.

Per-frame mistakes, for measuring what multi-view fusion wins back (both 0 by default, both seeded by
``config.seed``; the draws follow the order in which masks are encoded):

- ``label_noise`` P: each mask, independently, with probability P gets instead the feature of another class,
  drawn uniformly from the scene's classes other than the mask's dominant one (a mask mostly on background may
  get any of them);
- ``feature_noise`` S: Gaussian noise of standard deviation S per dimension is added to each unit feature, which
  is then normalised again.

:attr:`OracleEmbedder.counts` keeps how many masks were encoded and how many were swapped.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from o2vmap.perception.config import OracleConfig
from o2vmap.perception.embedder import Embedder, check_masks_for, check_texts, mask_confidence, normalise_rows
from o2vmap.perception.gt import check_instance_map
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.sentence import DIM, get_sentence_encoder


class OracleEmbedder(Embedder):
    """Ground-truth-derived features (384-d, all-MiniLM-L6-v2 space). ``simulated`` is True.

    ``encode_masks`` needs the ground-truth instance map and the class of each instance id.
    """

    name = "oracle"
    dim = DIM
    simulated = True

    def __init__(self, config: OracleConfig | None = None) -> None:
        """Load (or reuse) the sentence model.

        Args:
            config: Noise level, seed and sentence model.
        """
        self.config = config or OracleConfig()
        self.sentences = get_sentence_encoder(self.config.sentence_model, "cpu")
        self.rng = np.random.default_rng(self.config.seed)
        self.label = "SIMULATED from ground truth (oracle embedder), not a perception result"
        self.counts = {"masks": 0, "swapped": 0}
        """Masks encoded so far, and how many of them got another class's feature (``label_noise``)."""

    def encode_masks(  # type: ignore[override]
        self,
        rgb: np.ndarray,
        mask_set: MaskSet,
        instances: np.ndarray | None = None,
        classes: Mapping[int, str] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Simulated features of each mask.

        Args:
            rgb: uint8 ``(H, W, 3)`` (only its shape is used).
            mask_set: Masks of the image.
            instances: Integer ``(H, W)`` ground-truth instance map, 0 = none; required.
            classes: Class name of each instance id; ids without a name count as background.

        Returns:
            ``(features, confidence)``; confidence is the mask score (clipped) times the share of the mask's
            pixels that belong to a named class or, with ``background_phrase``, to the background (then 1).
            Without ``background_phrase``, masks on background only get a zero-confidence noise feature.

        Raises:
            ValueError: If ``instances`` or ``classes`` is missing or does not match.
        """
        rgb, mask_set = check_masks_for(rgb, mask_set)
        if instances is None or classes is None:
            raise ValueError("the oracle embedder needs instances=(H, W) id map and classes={id: name}")
        inst = check_instance_map(instances, rgb.shape[:2])
        if len(mask_set) == 0:
            return np.zeros((0, self.dim), dtype=np.float32), np.zeros(0, dtype=np.float32)
        ids = np.array(sorted(int(k) for k in classes if int(k) > 0), dtype=np.int64)
        names = sorted({classes[int(i)] for i in ids}) if ids.size else []
        class_emb = self.sentences.encode([self.config.class_template.format(n) for n in names])
        class_of_id = {int(i): names.index(classes[int(i)]) for i in ids}
        # per mask, pixel count of each instance id (vectorised: one bincount per mask over its pixels)
        lut = np.zeros(int(max(inst.max(), ids.max() if ids.size else 0)) + 1, dtype=np.int64)
        for i in ids:
            lut[i] = class_of_id[int(i)] + 1  # 0 = background
        pixel_class = lut[np.clip(inst, 0, None)]
        flat = mask_set.masks.reshape(len(mask_set), -1)
        counts = np.stack([np.bincount(pixel_class.reshape(-1)[m], minlength=len(names) + 1) for m in flat])
        inst_total = np.bincount(np.clip(inst, 0, None).reshape(-1), minlength=lut.size)
        areas = counts.sum(1)
        share = counts[:, 1:] / np.maximum(areas[:, None], 1)  # (M, C) pixel share of each class
        feats = share @ class_emb if names else np.zeros((len(mask_set), self.dim))
        if self.config.background_phrase is not None:
            background = self.sentences.encode([self.config.class_template.format(self.config.background_phrase)])
            bg_share = counts[:, :1] / np.maximum(areas[:, None], 1)
            feats = feats + bg_share * background[0]
            share = np.concatenate([share, bg_share], axis=1)
        # visibility: fraction of the dominant instance that the mask holds
        visible = np.zeros(len(mask_set))
        flat_inst = np.clip(inst, 0, None).reshape(-1)
        with_background = self.config.background_phrase is not None
        for k, m in enumerate(flat):  # per mask, not per pixel
            ids_in, n_in = np.unique(flat_inst[m], return_counts=True)
            fg = ids_in > 0
            if with_background and ids_in[np.argmax(n_in)] == 0:
                visible[k] = 1.0  # mostly background: the "background" feature is fully seen
            elif fg.any():
                j = np.argmax(np.where(fg, n_in, -1))
                visible[k] = n_in[j] / max(inst_total[ids_in[j]], 1)
        if self.config.label_noise > 0 and names:
            feats = self._swap_labels(feats, share[:, : len(names)], class_emb, share.sum(1) > 0)
        noise = self.rng.normal(size=feats.shape) * (self.config.noise * (1.0 - visible))[:, None]
        feats = normalise_rows(feats + noise)
        if self.config.feature_noise > 0:
            feats = normalise_rows(feats + self.rng.normal(scale=self.config.feature_noise, size=feats.shape))
        self.counts["masks"] += len(mask_set)
        confidence = mask_confidence(mask_set) * share.sum(1).astype(np.float32)
        return feats, confidence.astype(np.float32)

    def _swap_labels(
        self, feats: np.ndarray, class_share: np.ndarray, class_emb: np.ndarray, featured: np.ndarray
    ) -> np.ndarray:
        """``label_noise``: masks drawn with that probability get the feature of another of the scene's classes.

        Args:
            feats: ``(M, D)`` features before noise.
            class_share: ``(M, C)`` pixel share of each of the scene's classes in each mask.
            class_emb: ``(C, D)`` the classes' features.
            featured: ``(M,)`` masks that have a feature at all (not background-only without a background phrase).

        Returns:
            The features, swapped rows replaced.
        """
        count, classes = class_share.shape
        named = class_share.max(axis=1) > 0
        # the dominant named class, or ``classes`` (none) where the mask is mostly background or has no named pixel
        background = 1.0 - class_share.sum(axis=1)
        dominant = np.where(named & (class_share.max(axis=1) >= background), class_share.argmax(axis=1), classes)
        options = classes - (dominant < classes)  # the other classes
        swap = (self.rng.random(count) < self.config.label_noise) & featured & (options > 0)
        pick = np.floor(self.rng.random(count) * np.maximum(options, 1)).astype(np.int64)
        pick += (dominant < classes) & (pick >= dominant)  # skip the mask's own class
        out = np.array(feats, dtype=np.float64, copy=True)
        out[swap] = class_emb[pick[swap]]
        self.counts["swapped"] += int(swap.sum())
        return out

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """See :meth:`Embedder.encode_text`."""
        texts = check_texts(texts)
        return self.sentences.encode([self.config.class_template.format(t) for t in texts])
