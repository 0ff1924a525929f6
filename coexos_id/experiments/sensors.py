"""Sensor models of the Co-Exos test bench: what the logged channels add to the true motion.

Pure NumPy functions; every random draw comes from an explicit
``numpy.random.Generator`` argument, so a seed fixes the result bit for bit.

Instruments (paper §2.2 and §4) and the numbers assumed for them -- the paper
names the parts but gives no specifications, so these are typical figures of
each class of instrument, chosen on the cautious side (``datasets/README.md``,
"Sensor models", repeats them)::

    channel        instrument (paper)               model
    angle_R*_rad   AksIM absolute encoder (RLS)      quantised to 2*pi / 2**19 rad (19 bit, 12 urad)
    torque_R*_nm   M2210G torque sensor (SRI)        white noise 0.05 N*m sd + a bias per trial
                                                     (residual after taring) 0.15 N*m sd, 16-bit ADC
                                                     over +-100 N*m (3 mN*m steps)
    d1_m .. d3_m   WFS1000 draw-wire sensor (Fiaye)  gain error 0.1 % sd (linearity class 0.1 % FS),
                                                     white noise 0.1 mm sd, 0.05 mm resolution
    time offsets   separate acquisition paths        encoders = the log's clock (0); torque
                                                     amplifier 2 +- 0.5 ms; draw-wire DAQ on its
                                                     own clock, uniform in +-15 ms

A *delay* ``tau`` of a stream means: the sample stamped ``t`` holds the
physical value at ``t - tau`` (``tau > 0``: the stream lags the encoders).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# Acquisition streams: every channel belongs to exactly one.  The encoder
# stream defines the log's clock.
ENCODER, TORQUE, DRAW_WIRE = "encoder", "torque", "draw_wire"
STREAMS = (ENCODER, TORQUE, DRAW_WIRE)


@dataclasses.dataclass(frozen=True)
class Encoder:
    bits: int = 19

    @property
    def lsb_rad(self) -> float:
        return 2.0 * math.pi / 2 ** self.bits


@dataclasses.dataclass(frozen=True)
class TorqueSensor:
    noise_sd_nm: float = 0.05
    bias_sd_nm: float = 0.15
    lsb_nm: float = 200.0 / 2 ** 16


@dataclasses.dataclass(frozen=True)
class DrawWire:
    noise_sd_m: float = 1e-4
    gain_error_sd: float = 1e-3
    resolution_m: float = 5e-5


@dataclasses.dataclass(frozen=True)
class Timing:
    torque_delay_mean_s: float = 2e-3
    torque_delay_sd_s: float = 0.5e-3
    draw_wire_offset_max_s: float = 15e-3     # uniform in [-max, +max]


@dataclasses.dataclass(frozen=True)
class SensorModel:
    encoder: Encoder = Encoder()
    torque: TorqueSensor = TorqueSensor()
    draw_wire: DrawWire = DrawWire()
    timing: Timing = Timing()

    @staticmethod
    def ideal() -> "SensorModel":
        """No noise, bias, quantisation or offsets (for tests and noise-free studies)."""
        return SensorModel(Encoder(bits=62), TorqueSensor(0.0, 0.0, 0.0), DrawWire(0.0, 0.0, 0.0),
                           Timing(0.0, 0.0, 0.0))


def quantize(x: np.ndarray, lsb: float) -> np.ndarray:
    """Round to the nearest multiple of ``lsb`` (``lsb <= 0``: unchanged)."""
    x = np.asarray(x, dtype=float)
    return x if lsb <= 0 else np.round(x / lsb) * lsb


def encoder_rad(q_rad: np.ndarray, spec: Encoder) -> np.ndarray:
    """Absolute-encoder reading [rad] of true angles (any shape): quantisation only."""
    return quantize(q_rad, spec.lsb_rad)


def torque_sensor_nm(torque_nm: np.ndarray, rng: np.random.Generator, spec: TorqueSensor):
    """Torque-sensor reading of true torques (T, n) [N*m] -> (reading (T, n), bias (n,))."""
    torque_nm = np.asarray(torque_nm, dtype=float)
    n = torque_nm.shape[-1]
    bias = rng.normal(0.0, spec.bias_sd_nm, n) if spec.bias_sd_nm > 0 else np.zeros(n)
    noise = rng.normal(0.0, spec.noise_sd_nm, torque_nm.shape) if spec.noise_sd_nm > 0 else 0.0
    return quantize(torque_nm + bias + noise, spec.lsb_nm), bias


def draw_wire_m(d_m: np.ndarray, rng: np.random.Generator, spec: DrawWire):
    """Draw-wire reading of true displacements (T, n) [m] -> (reading (T, n), gain (n,)).

    The sensors are zeroed with the sliders at rest at the strapping pose, so
    there is no offset; the gain error is fixed per sensor and trial.
    """
    d_m = np.asarray(d_m, dtype=float)
    n = d_m.shape[-1]
    gain = 1.0 + (rng.normal(0.0, spec.gain_error_sd, n) if spec.gain_error_sd > 0 else np.zeros(n))
    noise = rng.normal(0.0, spec.noise_sd_m, d_m.shape) if spec.noise_sd_m > 0 else 0.0
    return quantize(gain * d_m + noise, spec.resolution_m), gain


def draw_delays(rng: np.random.Generator, spec: Timing) -> dict[str, float]:
    """Delay [s] of each stream for one trial (encoders: 0 by definition)."""
    torque = rng.normal(spec.torque_delay_mean_s, spec.torque_delay_sd_s) if spec.torque_delay_sd_s > 0 \
        else spec.torque_delay_mean_s
    dw = rng.uniform(-spec.draw_wire_offset_max_s, spec.draw_wire_offset_max_s) \
        if spec.draw_wire_offset_max_s > 0 else 0.0
    return {ENCODER: 0.0, TORQUE: float(torque), DRAW_WIRE: float(dw)}


def sample(t_fine_s: np.ndarray, x_fine: np.ndarray, t_sample_s: np.ndarray, delay_s: float = 0.0) -> np.ndarray:
    """Values at ``t_sample - delay`` by linear interpolation of a finely logged signal.

    ``t_fine_s`` (N,) increasing, ``x_fine`` (N,) or (N, n); times outside the
    fine log take its end values (the ends are a hold of the protocol).
    """
    x_fine = np.asarray(x_fine, dtype=float)
    t = np.asarray(t_sample_s, dtype=float) - delay_s
    if x_fine.ndim == 1:
        return np.interp(t, t_fine_s, x_fine)
    return np.stack([np.interp(t, t_fine_s, x_fine[:, k]) for k in range(x_fine.shape[1])], axis=1)


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One trial as the sensors log it, plus the sensor truth that produced it."""
    time_s: np.ndarray              # (T,)
    angles_rad: np.ndarray          # (T, 5)
    ref_rad: np.ndarray             # (T, 5) commanded (controller clock, exact)
    torques_nm: np.ndarray          # (T, 5)
    d_m: np.ndarray                 # (T, 3) d1-d3
    delays_s: dict[str, float]      # per stream
    torque_bias_nm: np.ndarray      # (5,)
    draw_wire_gain: np.ndarray      # (3,)


def measure(t_fine_s, angles_rad, ref_rad, torques_nm, d_m, sample_rate_hz: float,
            rng: np.random.Generator, model: SensorModel = SensorModel()) -> Measurement:
    """Sample a finely simulated trial (e.g. 1 kHz) at ``sample_rate_hz`` through the sensor models.

    Inputs are on the fine time base ``t_fine_s`` (N,): angles, references and
    torques (N, 5), displacements (N, 3).  The log starts at ``t_fine_s[0]`` and
    covers the fine log's span.  Draw order (fixed, for reproducibility):
    delays, torque bias and noise, draw-wire gain and noise.
    """
    t_fine_s = np.asarray(t_fine_s, dtype=float)
    if sample_rate_hz <= 0:
        raise ValueError(f"sample_rate_hz = {sample_rate_hz} must be positive")
    n = int(math.floor((t_fine_s[-1] - t_fine_s[0]) * sample_rate_hz + 1e-9)) + 1
    t = t_fine_s[0] + np.arange(n) / sample_rate_hz
    delays = draw_delays(rng, model.timing)
    torque, bias = torque_sensor_nm(sample(t_fine_s, torques_nm, t, delays[TORQUE]), rng, model.torque)
    d, gain = draw_wire_m(sample(t_fine_s, d_m, t, delays[DRAW_WIRE]), rng, model.draw_wire)
    angles = encoder_rad(sample(t_fine_s, angles_rad, t, delays[ENCODER]), model.encoder)
    ref = sample(t_fine_s, ref_rad, t)
    return Measurement(t, angles, ref, torque, d, delays, bias, gain)
