"""Published lookup tables: torque converter (K-factor, torque ratio) and engine torque map.

Source: MathWorks ``sldemo_autotrans`` (ARCH-COMP automatic-transmission benchmark) [V],
converted to SI [D].  Tables are interpolated with monotone cubic Hermite (PCHIP) so the
right-hand side is C1 (keeps the fixed-step integrator at its design order); the
Simulink demo interpolates linearly.  Differences between nodes: impeller torque up to
1.6 % (near SR = 0.93, where the K-factor bends sharply), torque ratio 0.4 %, engine
torque 1.3 N*m.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

#: N*m per ft*lb [D]
FTLB_TO_NM = 1.3558179483314004
#: rpm per rad/s
RPM_PER_RAD_S = 30.0 / np.pi

#: speed ratio N_turbine/N_engine of the converter tables [V]
SR_TABLE = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.81, 0.82, 0.83, 0.84,
                     0.85, 0.86, 0.87, 0.88, 0.89, 0.90, 0.92, 0.94])
#: K-factor [rpm/sqrt(ft*lb)] [V]
K_TABLE = np.array([137.465, 137.065, 135.864, 135.664, 137.565, 140.367, 145.269, 152.873,
                    162.977, 164.278, 166.179, 167.980, 170.081, 172.782, 175.383, 179.585,
                    183.587, 189.890, 197.694, 215.902, 244.516])
#: torque ratio T_turbine/T_impeller [V]
TR_TABLE = np.array([2.232, 2.075, 1.975, 1.846, 1.720, 1.564, 1.409, 1.254, 1.096, 1.080,
                     1.061, 1.043, 1.028, 1.012, 1.002, 1.002, 1.001, 0.998, 0.999, 1.001,
                     1.002])

#: K-factor extension above SR = 0.94 [E]: K = K_EXT * sqrt(0.06 / (1 - SR)) (T_i -> 0 at SR=1)
K_EXT = 244.5
#: above this speed ratio the closed-form extension is used directly
SR_K_FORMULA = 0.99

#: engine speeds of the torque map [rpm] [V]
ENGINE_RPM = np.arange(800.0, 4801.0, 400.0)
#: throttle rows of the torque map [%] [V]
THROTTLE_PCT = np.array([0.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0])
#: engine torque [ft*lb], rows = throttle, columns = rpm [V]
ENGINE_TORQUE_FTLB = np.array([
    [-40, -44, -49, -53, -57, -61, -65, -70, -74, -78, -82],
    [215, 117, 85, 66, 44, 29, 10, -2, -13, -22, -32],
    [245, 208, 178, 148, 122, 104, 85, 66, 48, 33, 18],
    [264, 260, 241, 219, 193, 167, 152, 133, 119, 96, 85],
    [264, 279, 282, 275, 260, 238, 223, 208, 189, 171, 152],
    [267, 290, 293, 297, 290, 275, 260, 256, 234, 212, 193],
    [267, 297, 305, 305, 305, 301, 293, 282, 267, 249, 226],
    [267, 301, 308, 312, 319, 323, 319, 316, 297, 279, 253],
    [267, 301, 312, 319, 327, 327, 327, 327, 312, 293, 267],
    [267, 301, 312, 319, 327, 334, 334, 334, 319, 305, 275],
], dtype=float)
#: engine torque [N*m] [D]
ENGINE_TORQUE_NM = ENGINE_TORQUE_FTLB * FTLB_TO_NM


def _pchip_nodes(x, y) -> np.ndarray:
    """(3, n) array of nodes, values and PCHIP node derivatives for the numba kernel."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    d = PchipInterpolator(x, y).derivative()(x)
    return np.stack([x, y, d])


def k_factor_nodes() -> np.ndarray:
    """K-factor table extended to SR = 0.99 with the closed-form tail [E]."""
    sr_ext = np.array([0.95, 0.96, 0.97, 0.98, SR_K_FORMULA])
    k_ext = K_EXT * np.sqrt(0.06 / (1.0 - sr_ext))
    return _pchip_nodes(np.r_[SR_TABLE, sr_ext], np.r_[K_TABLE, k_ext])


def torque_ratio_nodes() -> np.ndarray:
    """Torque-ratio table closed with TR(1) = 1 [E] (no power creation near lock-up)."""
    return _pchip_nodes(np.r_[SR_TABLE, 1.0], np.r_[TR_TABLE, 1.0])


def engine_map_row(throttle_pct: float) -> np.ndarray:
    """Engine torque [N*m] vs ``ENGINE_RPM`` at a throttle, linear between map rows."""
    thr = float(np.clip(throttle_pct, THROTTLE_PCT[0], THROTTLE_PCT[-1]))
    return np.array([np.interp(thr, THROTTLE_PCT, ENGINE_TORQUE_NM[:, j])
                     for j in range(ENGINE_RPM.size)])


def engine_map_nodes(throttle_pct: float) -> np.ndarray:
    """PCHIP nodes of the engine map row at ``throttle_pct`` (speed axis in rpm)."""
    return _pchip_nodes(ENGINE_RPM, engine_map_row(throttle_pct))


def engine_torque(rpm, throttle_pct: float = 30.0) -> np.ndarray:
    """Engine-map torque [N*m] at engine speed(s) ``rpm`` [rpm], held beyond the map ends."""
    n = engine_map_nodes(throttle_pct)
    return PchipInterpolator(n[0], n[1])(np.clip(rpm, n[0, 0], n[0, -1]))
