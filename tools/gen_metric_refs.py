#!/usr/bin/env python3
"""Reference values for sago's evaluation metrics (engine/src/metrics), from scikit-learn and scipy.

Writes engine/src/metrics/reference_values.json, which the metric tests read and compare to 1e-9.

    python3 -m venv venv && venv/bin/pip install -r tools/requirements-metrics.txt
    venv/bin/python tools/gen_metric_refs.py

Small labelings are stored literally. Larger ones are stored as generator specs that the Rust
tests expand with the same integer generator (SplitMix64), so the table stays small:

    {"random": {"seed": S, "n": N, "k": K}}          label_i = next() % K
    {"rects": {"seed": S, "w": W, "h": H, "k": K}}   K rectangles painted over background 0
    {"noisy": {"base": SPEC, "seed": S, "permille": P, "k": K}}
                                                      each label replaced by next() % K with
                                                      probability P / 1000 (decided by next() % 1000)
    {"image": {"seed": S, "len": L}}                  L floats in [0, 1): (next() >> 11) * 2^-53
    {"noisy_image": {"base": SPEC, "seed": S, "amp": A}}
                                                      clamp(x + (u - 0.5) * A, 0, 1), u as above

Every metric follows scikit-learn's definition (adjusted_rand_score, adjusted_mutual_info_score,
normalized_mutual_info_score, mutual_info_score); mIoU and identification accuracy use
scipy.optimize.linear_sum_assignment; SSIM is the 11x11 Gaussian (sigma 1.5) SSIM with zero
padding, C1 = 0.01^2, C2 = 0.03^2, averaged over pixels and channels.
"""

import json
import math
import os
import sys

import numpy as np
import scipy
import sklearn
from scipy.optimize import linear_sum_assignment
from scipy.signal import convolve2d
from sklearn.metrics import (
    adjusted_mutual_info_score,
    adjusted_rand_score,
    mutual_info_score,
    normalized_mutual_info_score,
)
from sklearn.metrics.cluster import contingency_matrix, entropy
from sklearn.metrics.cluster._expected_mutual_info_fast import expected_mutual_information

MASK64 = (1 << 64) - 1


class SplitMix64:
    def __init__(self, seed):
        self.state = seed & MASK64

    def next(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
        return z ^ (z >> 31)

    def unit(self):
        return (self.next() >> 11) * (1.0 / (1 << 53))


def expand(spec):
    if isinstance(spec, list):
        return spec
    (kind, p), = spec.items()
    if kind == "random":
        g = SplitMix64(p["seed"])
        return [g.next() % p["k"] for _ in range(p["n"])]
    if kind == "rects":
        g = SplitMix64(p["seed"])
        w, h = p["w"], p["h"]
        img = [0] * (w * h)
        for r in range(1, p["k"] + 1):
            x0 = g.next() % w
            y0 = g.next() % h
            rw = 1 + g.next() % max(1, w // 2)
            rh = 1 + g.next() % max(1, h // 2)
            for y in range(y0, min(y0 + rh, h)):
                for x in range(x0, min(x0 + rw, w)):
                    img[y * w + x] = r
        return img
    if kind == "noisy":
        base = list(expand(p["base"]))
        g = SplitMix64(p["seed"])
        for i in range(len(base)):
            if g.next() % 1000 < p["permille"]:
                base[i] = g.next() % p["k"]
        return base
    if kind == "image":
        g = SplitMix64(p["seed"])
        return [g.unit() for _ in range(p["len"])]
    if kind == "noisy_image":
        base = expand(p["base"])
        g = SplitMix64(p["seed"])
        return [min(max(x + (g.unit() - 0.5) * p["amp"], 0.0), 1.0) for x in base]
    raise ValueError(kind)


def miou(gt, pred, background=0):
    gt = np.asarray(gt, dtype=np.int64)
    pred = np.asarray(pred, dtype=np.int64)
    objects = [g for g in np.unique(gt) if g != background]
    if not objects:
        return None
    segments = np.unique(pred)
    m = np.zeros((len(segments), len(objects)))
    for pi, p in enumerate(segments):
        pm = pred == p
        for gi, g in enumerate(objects):
            gm = gt == g
            union = np.logical_or(pm, gm).sum()
            m[pi, gi] = np.logical_and(pm, gm).sum() / union if union else 0.0
    r, c = linear_sum_assignment(m, maximize=True)
    return float(m[r, c].sum() / len(objects))


def cluster_case(name, a_spec, b_spec):
    a = np.asarray(expand(a_spec), dtype=np.int64)
    b = np.asarray(expand(b_spec), dtype=np.int64)
    assert a.shape == b.shape
    out = {"name": name, "a": a_spec, "b": b_spec}
    out["ari"] = float(adjusted_rand_score(a, b))
    for m in ["arithmetic", "max", "min", "geometric"]:
        out["ami_" + m] = float(adjusted_mutual_info_score(a, b, average_method=m))
        out["nmi_" + m] = float(normalized_mutual_info_score(a, b, average_method=m))
    out["mi"] = float(mutual_info_score(a, b)) if len(a) else None
    if len(a):
        c = contingency_matrix(a, b, sparse=True)
        out["emi"] = float(expected_mutual_information(c, len(a)))
    else:
        out["emi"] = 0.0
    out["h_a"] = float(entropy(a))
    out["h_b"] = float(entropy(b))
    out["miou"] = miou(a, b)
    return out


def gaussian_window(size=11, sigma=1.5):
    g = np.array([math.exp(-((x - size // 2) ** 2) / (2.0 * sigma**2)) for x in range(size)])
    g = g / g.sum()
    return np.outer(g, g)


def ssim(a, b, w, h, c):
    a = np.asarray(a, dtype=np.float64).reshape(h, w, c)
    b = np.asarray(b, dtype=np.float64).reshape(h, w, c)
    win = gaussian_window()
    c1, c2 = 0.01**2, 0.03**2
    maps = []
    for ch in range(c):
        x, y = a[:, :, ch], b[:, :, ch]

        def f(z):
            return convolve2d(z, win, mode="same", boundary="fill", fillvalue=0.0)

        mx, my = f(x), f(y)
        sxx = f(x * x) - mx * mx
        syy = f(y * y) - my * my
        sxy = f(x * y) - mx * my
        maps.append(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2)))
    return float(np.mean(np.stack(maps)))


def psnr(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    mse = float(np.mean((a - b) ** 2))
    return None if mse == 0.0 else float(10.0 * math.log10(1.0 / mse))


def main():
    rng = np.random.default_rng(20261212)
    clusters = []

    # Edge cases and small structured labelings (several from scikit-learn's own tests).
    literal = [
        ("empty", [], []),
        ("one_sample", [0], [0]),
        ("one_sample_other_value", [3], [7]),
        ("one_cluster_each", [0, 0, 0, 0], [5, 5, 5, 5]),
        ("identical", [0, 0, 1, 1, 2, 2], [0, 0, 1, 1, 2, 2]),
        ("permuted", [0, 0, 1, 1, 2, 2], [2, 2, 0, 0, 1, 1]),
        ("one_vs_all_singletons", [0, 0, 0, 0], [0, 1, 2, 3]),
        ("all_singletons_vs_one", [0, 1, 2, 3], [1, 1, 1, 1]),
        ("all_singletons_both", [0, 1, 2, 3, 4], [4, 3, 2, 1, 0]),
        ("sklearn_doc_1", [0, 0, 1, 1], [0, 0, 1, 2]),
        ("sklearn_doc_2", [0, 0, 1, 2], [0, 0, 1, 1]),
        ("sklearn_doc_3", [0, 0, 0, 0], [0, 1, 2, 3]),
        ("sklearn_doc_4", [0, 0, 1, 1], [0, 1, 0, 1]),
        ("sklearn_ami_test", [1, 1, 1, 2, 2, 2, 3, 3, 3], [1, 1, 2, 2, 3, 3, 3, 3, 3]),
        ("large_label_values", [0, 65535, 65535, 1000, 1000, 0], [7, 7, 60000, 60000, 1, 1]),
        ("background_only_gt", [0, 0, 0, 0, 0], [0, 1, 1, 2, 2]),
        ("split_single_object", [1, 1, 1, 1, 1, 1], [0, 0, 0, 1, 1, 1]),
        ("two_vs_three", [0, 0, 0, 1, 1, 1], [0, 0, 1, 1, 2, 2]),
        ("disjoint_values", [10, 10, 20, 20, 30], [1, 2, 1, 2, 1]),
    ]
    for name, a, b in literal:
        clusters.append(cluster_case(name, a, b))

    # Random small labelings, stored literally.
    for i in range(300):
        n = int(rng.integers(1, 121))
        ka = int(rng.integers(1, 9))
        kb = int(rng.integers(1, 9))
        a = rng.integers(0, ka, n).tolist()
        if i % 3 == 0:
            # correlated: b copies a with some changes
            b = [x if rng.random() < 0.7 else int(rng.integers(0, kb)) for x in a]
        else:
            b = rng.integers(0, kb, n).tolist()
        clusters.append(cluster_case(f"random_small_{i}", a, b))

    # Larger generated labelings (image sized).
    seed = 1
    for n, k in [(1000, 2), (2000, 5), (4096, 8), (4096, 3), (10000, 12), (16384, 8), (16384, 2)]:
        clusters.append(
            cluster_case(
                f"random_{n}_{k}",
                {"random": {"seed": seed, "n": n, "k": k}},
                {"random": {"seed": seed + 1, "n": n, "k": k}},
            )
        )
        seed += 2
    for w, h, k in [(32, 32, 3), (64, 64, 5), (64, 48, 7), (128, 128, 7), (128, 128, 3), (100, 60, 10)]:
        gt = {"rects": {"seed": seed, "w": w, "h": h, "k": k}}
        seed += 1
        for permille in [0, 20, 200, 900]:
            pred = {"noisy": {"base": gt, "seed": seed, "permille": permille, "k": k + 2}}
            seed += 1
            clusters.append(cluster_case(f"rects_{w}x{h}_{k}_noise{permille}", gt, pred))
        other = {"rects": {"seed": seed, "w": w, "h": h, "k": k}}
        seed += 1
        clusters.append(cluster_case(f"rects_{w}x{h}_{k}_independent", gt, other))

    # Assignment (maximise the total weight) on rectangular matrices.
    assignments = []
    for i in range(120):
        r = int(rng.integers(1, 9))
        c = int(rng.integers(1, 9))
        if i % 4 == 0:
            w = rng.integers(0, 4, (r, c)).astype(np.float64)  # many ties
        else:
            w = np.round(rng.random((r, c)), 6)
        ri, ci = linear_sum_assignment(w, maximize=True)
        assignments.append(
            {"rows": r, "cols": c, "weights": w.flatten().tolist(), "best": float(w[ri, ci].sum())}
        )

    # Identification accuracy: Hungarian match of classes to codes over a confusion matrix.
    identification = []
    for i in range(60):
        r = int(rng.integers(1, 12))
        c = int(rng.integers(1, 14))
        m = rng.integers(0, 20, (r, c))
        if i % 5 == 0:
            m[:, :] = 0
            m[0, 0] = 5 if i % 10 == 0 else 0
        ri, ci = linear_sum_assignment(m, maximize=True)
        total = int(m.sum())
        identification.append(
            {
                "classes": r,
                "codes": c,
                "counts": m.flatten().astype(int).tolist(),
                "accuracy": None if total == 0 else float(m[ri, ci].sum() / total),
            }
        )

    # PSNR / SSIM.
    images = []
    for w, h, c, amp in [
        (1, 1, 1, 0.5), (5, 7, 1, 0.2), (11, 11, 3, 0.1), (16, 20, 3, 0.05), (32, 32, 3, 0.3),
        (40, 23, 1, 1.0), (12, 30, 2, 0.01), (64, 64, 3, 0.1), (23, 17, 3, 0.0), (6, 6, 4, 2.0),
    ]:
        a = {"image": {"seed": seed, "len": w * h * c}}
        seed += 1
        b = {"noisy_image": {"base": a, "seed": seed, "amp": amp}}
        seed += 1
        av, bv = expand(a), expand(b)
        images.append(
            {"w": w, "h": h, "c": c, "a": a, "b": b, "psnr": psnr(av, bv), "ssim": ssim(av, bv, w, h, c)}
        )

    out = {
        "generator": "tools/gen_metric_refs.py",
        "versions": {
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "scikit-learn": sklearn.__version__,
        },
        "clusters": clusters,
        "assignments": assignments,
        "identification": identification,
        "images": images,
    }
    path = os.path.join(os.path.dirname(__file__), "..", "engine", "src", "metrics", "reference_values.json")
    with open(path, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    print(f"wrote {len(clusters)} labelings, {len(assignments)} assignments, "
          f"{len(identification)} confusions, {len(images)} image pairs to {os.path.normpath(path)}")


if __name__ == "__main__":
    main()
