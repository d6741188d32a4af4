"""The forgetting factor of the on-line gz estimator (docs/MODEL.md §6.2, eq. 25–26).

The sliding least squares weights a sample of age a (in samples, the newest a = 0) by β^a:
R = Σ β^a F_a², Q = Σ β^a F_a Y_a, gz = Q / R. With uniform images and pure elevation steps
of one size d, every sample has F = d and Y = I_new − I_old = g·d with a g of our choosing
(no in-plane gradient, no in-plane motion), so the estimate is the β^a-weighted mean of the
last N_LS values of g, newest first: a known answer that changes if the ages are permuted
(e.g. reversed, the oldest sample weighted β^0 and the newest the most forgotten).
"""

import numpy as np
import pytest

from sonoservo.features.online import OnlineGradientEstimator

PS = (0.5e-3, 0.5e-3)   # pixel size (m)
D = 1.0e-3              # elevation step per sample (m), above d0 = 0.5 mm
# the gz "seen" by each successive sample (grey/m): 10, 40, 100, 20, 70, 30 grey per step
G = [1.0e4, 4.0e4, 1.0e5, 2.0e4, 7.0e4, 3.0e4]


def _roi(nv=6, nu=8):
    x = (np.arange(nu) - (nu - 1) / 2) * PS[0]
    y = (np.arange(nv) - (nv - 1) / 2) * PS[1]
    return np.meshgrid(x, y)


def _expected(g_seen, n_ls, beta):
    """β^a-weighted mean of the last n_ls values, a = 0 for the newest."""
    last = g_seen[::-1][:n_ls]
    w = beta ** np.arange(len(last))
    return float(np.dot(w, last) / w.sum())


@pytest.mark.parametrize("reference", ["previous", "keyframe"])
def test_forgetting_weights_newest_sample_most(reference):
    n_ls, beta = 3, 0.5
    x, y = _roi()
    est = OnlineGradientEstimator(x, y, PS, n_ls=n_ls, beta=beta, reference=reference)
    nv, nu = x.shape
    m = est.margin
    step = np.eye(4)
    step[2, 3] = D   # pure elevation step: F = z' = D at every pixel
    level = 100.0
    est.update(np.full((nv + 2 * m, nu + 2 * m), level, np.float32))   # no sample yet
    for j, g in enumerate(G, start=1):
        level += g * D
        _, _, gz = est.update(np.full((nv + 2 * m, nu + 2 * m), level, np.float32), step)
        assert est.n_samples == j
        assert est.updated.all()
        want = _expected(G[:j], n_ls, beta)
        np.testing.assert_allclose(gz, want, rtol=1e-5,
                                   err_msg=f"after {j} samples ({reference}): gz should weight "
                                           f"the newest sample by β^0, the oldest by β^{n_ls - 1}")
    # the full-window answer is far from the one with the ages reversed
    assert _expected(G, n_ls, beta) == pytest.approx((3e4 + 0.5 * 7e4 + 0.25 * 2e4) / 1.75)
    reversed_ = (0.25 * 3e4 + 0.5 * 7e4 + 1.0 * 2e4) / 1.75
    assert abs(float(gz.mean()) - reversed_) > 0.1 * abs(reversed_)


@pytest.mark.parametrize("model", ["gain", "affine"])
def test_a_gain_change_between_images_is_not_read_as_gz(model):
    """Images of a plane moving in elevation (I = base + gz·z) whose grey levels also get an
    offset (and a contrast change) from image to image, as when the scanner's gain drifts:
    with the photometric model the estimate is the true gz; without it the change is taken for
    an elevation derivative."""
    x, y = _roi(24, 32)
    rng = np.random.default_rng(1)
    nv, nu = x.shape
    ests = {m: OnlineGradientEstimator(x, y, PS, n_ls=3, beta=0.9, photometric=m) for m in ("constant", model)}
    m = ests["constant"].margin
    base = 100 + 40 * rng.standard_normal((nv + 2 * m, nu + 2 * m))
    gz_true = 5e3 * rng.standard_normal((nv + 2 * m, nu + 2 * m))   # grey/m, zero mean: 5 grey per mm
    step = np.eye(4)
    step[2, 3] = D
    for k in range(5):
        offset, contrast = 3.0 * k, (0.02 * k if model == "affine" else 0.0)
        img = ((1 + contrast) * (base + gz_true * D * k) + offset).astype(np.float32)
        for est in ests.values():
            est.update(img, None if k == 0 else step)
    core = gz_true[m:m + nv, m:m + nu]
    err = {k: float(np.sqrt(np.mean((e.gz - core) ** 2)) / np.sqrt(np.mean(core ** 2))) for k, e in ests.items()}
    assert err[model] < 0.25, err
    assert err["constant"] > 0.3, err
    with pytest.raises(ValueError, match="photometric"):
        OnlineGradientEstimator(x, y, PS, photometric="tgc")
