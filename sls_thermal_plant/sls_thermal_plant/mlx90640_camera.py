"""ADC-level MLX90640: renders a 24 x 32 temperature image (degC) into the raw subpage frames of a
device (834 words each), the inverse of :mod:`.mlx90640`'s conversion. Pure numpy, no ROS.

Per subpage frame (``render_subpage``):

1. auxiliary words consistent with the chosen Ta and Vdd (``encode_aux``): the VDDpix word
   (0x072A) from the Vdd equation, the PTAT word (0x0720) from the Ta equation with the template's
   VBE word (0x0700) kept, the compensation-pixel words (0x0708 / 0x0728) so that the CP's
   compensated signal equals the template frame's (a blind pixel does not see the scene), the gain
   word (0x070A) and every other auxiliary word copied from the template frame (default: the
   shipped device's subpage frame). All are rounded to integers, and the Ta and Vdd the
   conversion will decode from the rounded words (Ta steps ~0.11 degC per PTAT count on the
   shipped device) are the ones the pixels are rendered with, so aux rounding costs nothing in
   the round trip. Control register 1: the template's, with the refresh-rate bits 7..9 and the
   reading pattern bit 12 (1 = chess, the default, what the shipped device's register says;
   0 = interleaved) set; word 833 = the subpage number.
2. pixel words: for each pixel of the subpage, the real-valued signed word x whose conversion is the
   pixel's temperature (emissivity and reflected temperature given; Tr default Ta - 8 degC, as the
   conversion's default): the conversion's closed form solved for the word, then Newton steps on
   the conversion itself (``mlx90640._to_core``, the very code that converts), to < 1e-9 degC.
   Pixels of the other subpage carry the template's words (the device leaves the last values of
   the other subpage in RAM; the conversion ignores them).
3. pixel noise: x + N(0, sigma_p^2) counts, sigma_p = NETD / s_p, with s_p the pixel's
   sensitivity dTo/dword at To = 25 degC (the NETD's reference scene) under the same Ta/Vdd: the
   noise is the detector's, in counts, so a hot scene (T^3 law) shows less degC noise than a cold
   one. NETD(refresh rate) = 0.1 K rms x sqrt(rate / 1 Hz) (``netd``).
4. ADC quantisation: round(x) (integer word), saturated to the signed 16-bit range, stored as
   uint16 (two's complement).

NETD figure and its source: the MLX90640 datasheet (Melexis, rev. 11, 3 Aug 2018, "Features and
benefits": "NETD 0.1K RMS @1Hz refresh rate"). The datasheet's NETD-vs-refresh-rate table was
not available to this project; the other rates use the white-noise scaling sqrt(rate / 1 Hz)
(integration time per subpage ~ 1 / rate), i.e. 0.2 K at 4 Hz, 0.8 K at 64 Hz: a derived
figure, not the table's. Pass ``netd=`` explicitly to use the table's value.

Subpages: the device alternates subpage 0, 1, 0, 1, ... at its refresh rate; a full image needs
two. :class:`AdcCamera` renders both subpages of one image (``render``: subpage 0 first) from the
same scene (the scene is constant within a control tick in the simulator), so the device's
refresh rate is twice the rate at which full images are taken.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import mlx90640 as mlx

__all__ = ["NETD_1HZ", "netd", "refresh_code", "encode_aux", "pixel_words", "render_subpage",
           "AdcCameraConfig", "AdcCamera", "quantisation_step"]

#: NETD at 1 Hz refresh rate (K rms), MLX90640 datasheet rev. 11 "Features and benefits".
NETD_1HZ = 0.1
_RATES = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)     # control register 1 bits 7..9 = index
_NEWTON_STEPS = 8


def netd(refresh_rate_hz: float) -> float:
    """Pixel noise (K rms) at a device refresh rate: 0.1 K x sqrt(rate / 1 Hz) (see module doc)."""
    refresh_code(refresh_rate_hz)
    return NETD_1HZ * math.sqrt(refresh_rate_hz / 1.0)


def refresh_code(refresh_rate_hz: float) -> int:
    """Control register 1 bits 7..9 of a refresh rate (0.5 Hz -> 0 ... 64 Hz -> 7)."""
    if refresh_rate_hz not in _RATES:
        raise mlx.Mlx90640Error(f"refresh_rate_hz must be one of the MLX90640 rates {list(_RATES)} Hz "
                                f"(got {refresh_rate_hz})")
    return _RATES.index(refresh_rate_hz)


def _u16(signed):
    return np.asarray(signed, dtype=np.int64) & 0xFFFF


def _signed(words):
    w = np.asarray(words, dtype=np.int64)
    return np.where(w > 32767, w - 65536, w)


def _round_word(x, what):
    if not np.isfinite(x):
        raise mlx.Mlx90640Error(f"{what}: the requested value gives a non-finite word")
    r = int(np.round(x))
    if not -32768 <= r <= 32767:
        raise mlx.Mlx90640Error(f"{what}: word {r} outside the signed 16-bit range (value out of range)")
    return r


def encode_aux(params, template, subpage, *, ta=None, vdd=None, pattern="chess", refresh_rate_hz=None):
    """A frame (int64, 834 words) whose auxiliary words, control register and subpage number encode
    ``ta`` (degC) and ``vdd`` (V) (None: the template's words); pixel words = the template's."""
    ctrl, _ = mlx.validate_frame(template)
    if subpage not in (0, 1):
        raise mlx.Mlx90640Error(f"subpage must be 0 or 1, got {subpage!r}")
    mode = mlx._mode(ctrl, pattern)
    ctrl = (ctrl & ~0x1000) | (0x1000 if mode == 1 else 0)
    if refresh_rate_hz is not None:
        ctrl = (ctrl & ~(0x7 << 7)) | (refresh_code(refresh_rate_hz) << 7)
    out = np.array(template, dtype=np.int64)
    out[mlx._W_CTRL], out[mlx._W_SUBPAGE] = ctrl, subpage
    p = params
    tmpl = out.astype(float)            # the template's words (its CP signal is kept)
    res_corr = 2.0 ** p.resolutionEE / 2.0 ** ((ctrl >> 10) & 0x3)
    if vdd is not None:
        out[mlx._W_VDD] = _u16(_round_word(((vdd - 3.3) * p.kVdd + p.vdd25) / res_corr, "Vdd"))
    v = float(mlx._vdd(p, out.astype(float), ctrl))
    if ta is not None:
        vbe = float(_signed(out[mlx._W_VBE]))
        r = ((ta - 25.0) * p.KtPTAT + p.vPTAT25) * (1.0 + p.KvPTAT * (v - 3.3)) / 2.0 ** 18
        out[mlx._W_PTAT] = _u16(_round_word(r * vbe / (1.0 - r * p.alphaPTAT), "Ta"))
    t = float(mlx._ta(p, out.astype(float), v))
    # compensation pixels: the template's compensated CP signal at the new Ta / Vdd
    kgain = p.gainEE / float(_signed(out[mlx._W_GAIN]))
    dta, dv = t - 25.0, v - 3.3
    for sub, w in ((0, mlx._W_CP0), (1, mlx._W_CP1)):
        aux_sub = mlx._Aux(p, tmpl, ctrl, sub, mode, 0.95, None)
        cp_off = p.cpOffset[0]
        if sub == 1:
            cp_off = p.cpOffset[1] + (p.ilChessC[0] if mode != p.calibrationModeEE else 0.0)
        target = float(aux_sub.pix_os_cp)
        out[w] = _u16(_round_word((target + cp_off * (1 + p.cpKta * dta) * (1 + p.cpKv * dv)) / kgain,
                                  f"compensation pixel {sub}"))
    return out


def _pixel_setup(params, pixels):
    p = np.asarray(pixels)
    il = ((p // mlx.COLUMNS) % 2).astype(float)
    conv = np.array([0.0, -1.0, 0.0, 1.0])[p % 4] * (1.0 - 2.0 * il)
    return params.alpha[p], params.offset[p], params.kta[p], params.kv[p], il, conv


def _forward(params, aux, raw, consts):
    return mlx._to_core(params, aux, raw, *consts)


def pixel_words(params, frame, to_degC, emissivity=0.95, tr=None, *, pixels=None, pattern=None):
    """Real-valued signed pixel words whose conversion (frame's aux words, ``emissivity``, ``tr``)
    is ``to_degC`` (the 768-image, or values for ``pixels``). Returns (words, pixels)."""
    ctrl, sub = mlx.validate_frame(frame)
    mode = mlx._mode(ctrl, pattern)
    if pixels is None:
        pixels = np.flatnonzero(mlx.pixel_subpage(np.arange(mlx.PIXELS), mode) == sub)
        target = np.asarray(to_degC, dtype=float).reshape(-1)[pixels]
    else:
        pixels = np.asarray(pixels, dtype=int)
        target = np.asarray(to_degC, dtype=float).reshape(-1)
    if not np.all(np.isfinite(target)):
        raise mlx.Mlx90640Error("image: temperatures must be finite")
    if np.any(target <= -273.15):
        raise mlx.Mlx90640Error(f"image: temperature {target.min():.6g} degC is below absolute zero")
    p = params
    aux = mlx._Aux(p, np.asarray(frame, dtype=float), ctrl, sub, mode, emissivity, tr)
    consts = _pixel_setup(p, pixels)
    alpha, offset, kta, kv, il, conv = consts
    # closed-form inverse (g of the extended ranges at the target), then Newton on the conversion
    a = (alpha - p.tgc * aux.cp_alpha) * (1.0 + p.KsTa * aux.dta)
    v_ir = ((target + 273.15) ** 4 - aux.ta_r) * a * mlx._g_range(p, target)
    pix = (v_ir + p.tgc * aux.pix_os_cp) * emissivity
    if aux.mode != p.calibrationModeEE:
        pix = pix - (p.ilChessC[2] * (2.0 * il - 1.0) - p.ilChessC[1] * conv)
    pix = pix + offset * (1.0 + kta * aux.dta) * (1.0 + kv * aux.dv)
    x = pix / aux.kgain
    # chord steps with the slope of the first guess: the conversion is close to affine in the word
    # over a few counts, so each step gains ~3 decades (measured: 0.6 -> 7e-4 -> 2e-6 -> 5e-9 degC)
    d = _forward(p, aux, x + 0.5, consts) - _forward(p, aux, x - 0.5, consts)
    for _ in range(_NEWTON_STEPS):
        r = _forward(p, aux, x, consts) - target
        if not np.all(np.isfinite(r)):
            bad = int(pixels[np.flatnonzero(~np.isfinite(r))[0]])
            raise mlx.Mlx90640Error(f"image: pixel {bad} ({target[np.flatnonzero(pixels == bad)[0]]:.6g} degC) "
                                    "has no raw word (outside what the device can convert)")
        if np.max(np.abs(r)) < 1e-10:
            break
        x = x - r / d
    return x, pixels


def quantisation_step(params, frame, words, pixels, emissivity=0.95, tr=None, *, pattern=None):
    """|To(x + 0.5) - To(x - 0.5)| (degC) of each pixel at real words ``x``: one ADC count."""
    ctrl, sub = mlx.validate_frame(frame)
    mode = mlx._mode(ctrl, pattern)
    aux = mlx._Aux(params, np.asarray(frame, dtype=float), ctrl, sub, mode, emissivity, tr)
    consts = _pixel_setup(params, pixels)
    return np.abs(_forward(params, aux, words + 0.5, consts) - _forward(params, aux, words - 0.5, consts))


def _sensitivity_25(params, frame, pixels, emissivity, tr, pattern):
    """dTo/dword (degC per count) of ``pixels`` at To = 25 degC (the NETD's reference scene)."""
    x, _ = pixel_words(params, frame, np.full(len(pixels), 25.0), emissivity, tr, pixels=pixels, pattern=pattern)
    return quantisation_step(params, frame, x, pixels, emissivity, tr, pattern=pattern)


def render_subpage(params, image, subpage, *, template=None, ta=None, vdd=None, emissivity=0.95, tr=None,
                   pattern="chess", refresh_rate_hz=None, noise_counts=None, rng=None):
    """The raw frame (int64 words 0..0xFFFF, shape (834,)) of ``subpage`` seeing ``image``
    ((24, 32) or (768,) degC). ``noise_counts``: per-pixel noise std in counts (array over the
    subpage's pixels or a scalar; None / 0 = off), drawn from ``rng``. Returns (frame, real words
    before noise and rounding, pixels)."""
    img = np.asarray(image, dtype=float)
    if img.size != mlx.PIXELS:
        raise mlx.Mlx90640Error(f"image: expected {mlx.ROWS}x{mlx.COLUMNS} temperatures, got shape {img.shape}")
    template = mlx.load_frames()[0] if template is None else template
    out = encode_aux(params, template, subpage, ta=ta, vdd=vdd, pattern=pattern, refresh_rate_hz=refresh_rate_hz)
    x, pixels = pixel_words(params, out, img.reshape(-1), emissivity, tr)
    y = x
    if noise_counts is not None and np.any(np.asarray(noise_counts) > 0):
        if rng is None:
            raise mlx.Mlx90640Error("render_subpage: pixel noise needs an rng")
        y = x + rng.standard_normal(x.shape) * noise_counts
    out[pixels] = _u16(np.clip(np.round(y), -32768, 32767))
    return out, x, pixels


@dataclasses.dataclass(frozen=True)
class AdcCameraConfig:
    """``image_rate_hz``: full images per second (the control rate); the device runs at twice that
    (two subpages per image). ``ta`` degC / ``vdd`` V: None = the template's auxiliary words.
    ``emissivity``/``tr``: the scene's (render); ``conversion_emissivity``/``conversion_tr``: what
    the conversion assumes (tr None = Ta - 8). ``netd``: K rms at 25 degC; None = the datasheet
    figure at the device's rate (:func:`netd`), 0 = no pixel noise."""
    image_rate_hz: float = 4.0
    ta: float | None = None
    vdd: float | None = None
    emissivity: float = 0.95
    tr: float | None = None
    conversion_emissivity: float = 0.95
    conversion_tr: float | None = None
    pattern: str = "chess"
    netd: float | None = None
    seed: int = 0

    def __post_init__(self):
        refresh_code(self.device_rate_hz)
        if self.pattern not in ("chess", "interleaved"):
            raise mlx.Mlx90640Error(f"pattern must be 'chess' or 'interleaved', got {self.pattern!r}")
        for name in ("emissivity", "conversion_emissivity"):
            e = getattr(self, name)
            if not (isinstance(e, (int, float)) and 0.0 < e <= 1.0):
                raise mlx.Mlx90640Error(f"{name} must lie in (0, 1], got {e!r}")
        if self.netd is not None and not (math.isfinite(self.netd) and self.netd >= 0):
            raise mlx.Mlx90640Error(f"netd must be >= 0 K, got {self.netd!r}")
        for name in ("ta", "tr", "conversion_tr"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and -273.15 < v < 1000):
                raise mlx.Mlx90640Error(f"{name} must be a finite temperature in degC, got {v!r}")
        if self.vdd is not None and not (math.isfinite(self.vdd) and 2.0 < self.vdd < 4.0):
            raise mlx.Mlx90640Error(f"vdd must be a supply voltage in (2, 4) V, got {self.vdd!r}")

    @property
    def device_rate_hz(self) -> float:
        return 2.0 * self.image_rate_hz

    @property
    def netd_k(self) -> float:
        return netd(self.device_rate_hz) if self.netd is None else float(self.netd)


class AdcCamera:
    """The device of ``eeprom`` (832 words; default the shipped one) seeing 24 x 32 images."""

    def __init__(self, config: AdcCameraConfig = AdcCameraConfig(), eeprom=None, template=None):
        self.config = config
        self.eeprom = mlx.load_eeprom() if eeprom is None else np.asarray(eeprom)
        self.params = mlx.extract_parameters(self.eeprom)
        template = mlx.load_frames()[0] if template is None else template
        c = config
        self._aux = [encode_aux(self.params, template, s, ta=c.ta, vdd=c.vdd, pattern=c.pattern,
                                refresh_rate_hz=c.device_rate_hz) for s in (0, 1)]
        self._noise = []
        for s in (0, 1):
            pixels = np.flatnonzero(mlx.pixel_subpage(np.arange(mlx.PIXELS), 1 if c.pattern == "chess" else 0) == s)
            sens = _sensitivity_25(self.params, self._aux[s], pixels, c.emissivity, c.tr, None)
            self._noise.append(c.netd_k / sens if c.netd_k > 0 else None)

    @property
    def ta(self) -> float:
        """Ta (degC) the device's frames encode (after rounding of the PTAT word)."""
        return float(mlx.ta(self.params, self._aux[0]))

    @property
    def vdd(self) -> float:
        return float(mlx.vdd(self.params, self._aux[0]))

    def noise_counts(self, subpage: int):
        """Per-pixel noise std (counts) of the subpage's pixels, or None."""
        return self._noise[subpage]

    def render(self, image, rng=None) -> np.ndarray:
        """The two subpage frames (int64, shape (2, 834), subpage 0 first) of one image (degC)."""
        c = self.config
        if rng is None and c.netd_k > 0:
            raise mlx.Mlx90640Error("AdcCamera.render: pixel noise is on (netd > 0) and needs an rng")
        frames = []
        for s in (0, 1):
            out, x, pixels = self._render_words(image, s)
            y = x if self._noise[s] is None else x + rng.standard_normal(x.shape) * self._noise[s]
            out[pixels] = _u16(np.clip(np.round(y), -32768, 32767))
            frames.append(out)
        return np.stack(frames)

    def _render_words(self, image, s):
        img = np.asarray(image, dtype=float)
        if img.size != mlx.PIXELS:
            raise mlx.Mlx90640Error(f"image: expected {mlx.ROWS}x{mlx.COLUMNS} temperatures, got shape {img.shape}")
        out = self._aux[s].copy()
        x, pixels = pixel_words(self.params, out, img.reshape(-1), self.config.emissivity, self.config.tr)
        return out, x, pixels

    def frame(self, image, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """(raw frames (2, 834), converted image (24, 32) float degC) of control tick ``tick``; the
        noise is drawn from ``default_rng([seed, tick, 90640])`` (reproducible per tick)."""
        rng = np.random.default_rng([self.config.seed, int(tick), 90640])
        raw = self.render(image, rng)
        return raw, self.convert(raw)

    def convert(self, frames) -> np.ndarray:
        """The conversion (24, 32 degC) of two subpage frames with the conversion's assumptions."""
        c = self.config
        return mlx.temperatures(self.params, [np.asarray(f, dtype=float) for f in frames],
                                c.conversion_emissivity, c.conversion_tr)
