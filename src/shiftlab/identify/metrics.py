"""Fit metrics: NRMSE fit % (MATLAB ``compare``), RMSE in physical units, residual ACF."""

from __future__ import annotations

import numpy as np

from shiftlab.data import Experiment, Scales


def nrmse_fit(y, yhat) -> float:
    """100·(1 − ‖y − ŷ‖/‖y − mean y‖) along axis 0 (−inf..100; 100 is perfect)."""
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    if not np.all(np.isfinite(yhat)):
        return float("-inf")
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        return 100.0 if np.allclose(y, yhat) else float("-inf")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def fit_text(v) -> str:
    """An NRMSE fit % for people: "82.5 %", or "diverged" where the simulation left the
    valid region (the metric is -inf or NaN there, None in JSON)."""
    return f"{v:.1f} %" if v is not None and np.isfinite(v) else "diverged"


def rmse_physical(y, yhat, channel: str, scales: Scales) -> float:
    """RMSE of normalized signals converted to the channel's physical unit."""
    d = np.asarray(y, float) - np.asarray(yhat, float)
    if not np.all(np.isfinite(d)):
        return float("inf")
    return float(Experiment.denormalize(channel, np.sqrt(np.mean(d**2)), scales))


def autocorrelation(res, max_lag: int = 20) -> np.ndarray:
    """Normalized autocorrelation ρ(0..max_lag) of a residual sequence (ρ(0) = 1)."""
    r = np.asarray(res, float) - np.mean(res)
    K = r.size
    c0 = float(r @ r)
    if c0 == 0 or not np.isfinite(c0):
        return np.zeros(max_lag + 1)
    L = min(max_lag, K - 1)
    out = np.array([float(r[: K - k] @ r[k:]) / c0 for k in range(L + 1)])
    return np.pad(out, (0, max_lag - L))


def channel_metrics(y, yhat, measured, scales, max_lag: int = 20) -> dict:
    """{channel: {"fit": %, "rmse": physical, "unit": str, "acf1": ρ(1),
    "acf_outside": fraction of lags 1..max_lag outside ±1.96/√K (whiteness)}}."""
    from shiftlab.data.experiment import CANONICAL_COLUMNS, SIGNAL_SOURCES

    out = {}
    K = y.shape[0]
    for c, name in enumerate(measured):
        acf = autocorrelation(y[:, c] - yhat[:, c], max_lag) if np.all(
            np.isfinite(yhat[:, c])) else np.full(max_lag + 1, np.nan)
        band = 1.96 / np.sqrt(K)
        out[name] = {
            "fit": nrmse_fit(y[:, c], yhat[:, c]),
            "rmse": rmse_physical(y[:, c], yhat[:, c], name, scales),
            "unit": CANONICAL_COLUMNS[SIGNAL_SOURCES[name][0]],
            "acf1": float(acf[1]) if max_lag >= 1 else float("nan"),
            "acf_outside": float(np.mean(np.abs(acf[1:]) > band)) if max_lag >= 1 else 0.0,
        }
    return out
