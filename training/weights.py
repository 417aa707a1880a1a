"""Class weights for the loss: median-frequency balancing (Eigen & Fergus; SegNet).

freq(c) = pixels of c / pixels of the images that contain c; weight(c) = median(freq) / freq(c),
the median taken over the classes that occur. A class that never occurs in the training
subset (a species without twigs) gets weight 0 instead of a division by zero: it has no
pixels, so its weight cannot act in the loss, and no NaN reaches the optimizer.
"""
from __future__ import annotations

import numpy as np

VOID = 255


class PixelCounter:
    def __init__(self, num_classes: int) -> None:
        self.k = num_classes
        self.class_pixels = np.zeros(num_classes, np.int64)
        self.image_pixels = np.zeros(num_classes, np.int64)  # labelled pixels of images containing c

    def add(self, labels: np.ndarray) -> None:
        lab = labels[labels != VOID].astype(np.int64)
        lab = lab[lab < self.k]
        counts = np.bincount(lab, minlength=self.k)
        self.class_pixels += counts
        self.image_pixels[counts > 0] += lab.size


def median_frequency_weights(class_pixels, image_pixels) -> np.ndarray:
    class_pixels = np.asarray(class_pixels, np.float64)
    image_pixels = np.asarray(image_pixels, np.float64)
    present = (class_pixels > 0) & (image_pixels > 0)
    w = np.zeros(class_pixels.shape)
    if not present.any():
        return w
    freq = class_pixels[present] / image_pixels[present]
    w[present] = np.median(freq) / freq
    return w
