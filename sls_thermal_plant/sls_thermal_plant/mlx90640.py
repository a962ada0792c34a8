"""MLX90640 conversion: EEPROM -> calibration parameters, raw subpage frame -> Vdd, Ta, To.

Pure numpy, no ROS imports. Written from the manufacturer's documentation: the driver
documentation shipped with the reference data (``mlx90640-driver.pdf``, sections 3.2.2
``MLX90640_ExtractParameters``, 3.4.1 ``MLX90640_GetVdd``, 3.4.2 ``MLX90640_GetTa``, 3.4.3
``MLX90640_CalculateTo``, 3.5.1 ``MLX90640_BadPixelsCorrection``) describes the API and the data
layout (832 EEPROM words from 0x2400; 834 frame words: 768 pixels from RAM 0x0400, 64 auxiliary
words from 0x0700, control register 1 (0x800D), subpage number; emissivity; reflected temperature
Tr = Ta - 8 degC in open air). That document does NOT contain the formulas (its README says it
does): they are those of the MLX90640 datasheet, chapter "Calculation" ("Restoring calibration
data from EEPROM", "Temperature calculation"), implemented here from that description; the step
names below are the datasheet's (its section numbering differs between revisions, so none is
given). The manufacturer's C library was not used.

Units: voltages in V, temperatures in degC (Kelvin internally where the datasheet uses
(T + 273.15)^4), raw words as ADC counts (uint16, two's complement where signed).

Parameters ("Restoring calibration data from EEPROM", :func:`extract_parameters`; constants)
    Vdd sensor:   kVdd = signed8(EE[0x2433] >> 8) * 2^5, vdd25 = ((EE[0x2433] & 0xFF) - 256) * 2^5 - 2^13
    Ta sensor:    KvPTAT = signed6(EE[0x2432] >> 10) / 2^12, KtPTAT = signed10(EE[0x2432] & 0x3FF) / 2^3,
                  vPTAT25 = signed16(EE[0x2431]), alphaPTAT = (EE[0x2410] >> 12) / 2^2 + 8
    Offset:       offset = offsetAverage(0x2411) + OCCrow(0x2412..) 2^occScaleRow
                  + OCCcolumn(0x2418..) 2^occScaleColumn + signed6(EE[pix] >> 10) 2^occScaleRemnant
    Sensitivity:  alpha = (alphaRef(0x2421) + ACCrow(0x2422..) 2^accScaleRow + ACCcolumn(0x2428..)
                  2^accScaleColumn + signed6((EE[pix] >> 4) & 0x3F) 2^accScaleRemnant) / 2^(alphaScale + 30)
    Kv:           kv = KvRC(0x2434, by row/column parity) / 2^KvScale (0x2438 bits 8..11)
    Kta:          kta = (KtaRC(0x2436/0x2437, by parity) + signed3((EE[pix] >> 1) & 7) 2^KtaScale2)
                  / 2^(KtaScale1 + 8)
    GAIN (0x2430), KsTa (0x243C high byte / 2^13), corner temperatures CT and KsTo of the 4
    ranges (0x243D..0x243F; CT1 = -40, CT2 = 0 degC), compensation pixel (CP) alpha/offset of both
    subpages and its Kv/Kta (0x2439..0x243B), TGC (0x243C low byte / 2^5), resolution control
    (0x2438 bits 12..13), chess/interleave constants ilChessC (0x2435) and the calibration
    pattern (0x240A bit 11: 0 = calibrated in chess pattern).
    Pixel words 0x2440..0x273F: 0x0000 = broken pixel, bit 0 set = outlier (datasheet EEPROM map
    notes). Checked: at most 4 broken + outlier pixels, no two of them adjacent (the 8 grid
    neighbours), device-select bit 6 of 0x240A clear (the EEPROM is a MLX90640's), every
    parameter that is a divisor or must be positive (kVdd, KtPTAT, GAIN, alpha, CP alpha, the
    alpha correction of every range) is so, CT2 < CT3 < CT4. A violation raises
    :class:`Mlx90640Error` naming the EEPROM address and the problem.

Conversion of one subpage frame ("Temperature calculation"; :func:`pixel_temperature`,
:func:`object_temperatures`)
    resolution correction   resolutionCorr = 2^resolutionEE / 2^resolutionRAM,
                            resolutionRAM = control register 1 bits 10..11 (frame word 832)
    supply voltage          Vdd = (resolutionCorr * VDDpix(0x072A) - vdd25) / kVdd + 3.3   [V]
    ambient temperature     VPTATart = VPTAT(0x0720) / (VPTAT * alphaPTAT + VBE(0x0700)) * 2^18,
                            Ta = (VPTATart / (1 + KvPTAT (Vdd - 3.3)) - vPTAT25) / KtPTAT + 25   [degC]
    gain compensation       Kgain = GAIN / gain(0x070A); pix_gain = pixel * Kgain
    offset, Ta and Vdd compensation
                            pix_os = pix_gain - offset (1 + kta (Ta - 25)) (1 + kv (Vdd - 3.3))
                            (a frame read in the other pattern than the calibration one: + ilChessC3
                            (2 ilPattern - 1) - ilChessC2 conversionPattern, and ilChessC1 added to
                            the subpage-1 CP offset; NOT checked against reference data)
    compensation pixel      pix_os_cp_spX = CP(0x0708 / 0x0728) Kgain - offCP_spX (1 + KtaCP (Ta - 25))
                            (1 + KvCP (Vdd - 3.3))
    emissivity compensation V_IR = pix_os / emissivity
    gradient compensation   V_IR -= TGC pix_os_cp_sp(subpage)
    normalising to sensitivity
                            alpha_comp = (alpha - TGC alphaCP_sp(subpage)) (1 + KsTa (Ta - 25))
    calculating To          Ta_r = Tr_K^4 - (Tr_K^4 - Ta_K^4) / emissivity,
                            Sx = KsTo2 (alpha_comp^3 V_IR + alpha_comp^4 Ta_r)^(1/4),
                            To = (V_IR / (alpha_comp (1 - KsTo2 273.15) + Sx) + Ta_r)^(1/4) - 273.15
    extended temperature ranges
                            To = (V_IR / (alpha_comp g(To)) + Ta_r)^(1/4) - 273.15, with
                            g(T) = alphaCorrR_x (1 + KsTo_x (T - CT_x)) in the range x of T.
                            g is continuous and piecewise linear in T; it is written with
                            np.minimum / np.maximum (no branch on T), so the same code runs on
                            floats, numpy arrays and the project's uncertain values. It is applied
                            to every pixel, also in range 2 (0 .. CT3), where it is one fixed-point
                            refinement of the closed form: with it this device's reference
                            temperatures (the manufacturer's library) match to 2.3e-4 degC, with the
                            closed form alone only to 4.5e-3 degC. Ranges 1, 3, 4 (To < 0 or > CT3)
                            are implemented but not covered by the reference data (21..50 degC).
    Pixel pattern: row = p // 32, column = p % 32, ilPattern = row % 2, chessPattern = ilPattern
    xor column % 2; a pixel belongs to the frame's subpage in chess mode if chessPattern ==
    subpage, in interleaved mode if ilPattern == subpage. The mode comes from control register
    bit 12 (1 = chess) unless ``pattern="chess"|"interleaved"`` is given.

    Broken / outlier pixels (3.5.1, ``MLX90640_BadPixelsCorrection``: the document says they are
    corrected "using different filtering methods" without giving the filter). Implemented here:
    the To of a listed pixel is replaced by the MEAN of its valid grid neighbours measured in the
    same subpage (chess: the diagonal neighbours; interleaved: left/right in the same row), i.e. a
    fixed linear filter, so it also propagates uncertain values. The manufacturer's library may
    use a median / other neighbour set; it is not the same code. Disable with ``correct_bad=False``.
    The reference device has no broken or outlier pixel, so this correction is tested only on
    synthetic EEPROMs (a pixel word set to 0x0000).

Two's complement of raw words on uncertain inputs: a word is decoded from its nominal value
(the float itself, per sample for numpy arrays, the mean for an uncertain value); an uncertain word
whose distribution reaches the wrap-around at 32767.5 (mean within 10 std) is refused.

Uncertain values: the "exact" method linearises each nonlinear step with a Gaussian residual; for
pixel 400 of the reference frame with word quantisation U(-0.5, 0.5) and emissivity U(0.93, 0.97)
its W1 to a 10^6-sample Monte Carlo is ~1.5e-3 degC (0.7 % of the std 0.224 degC), about 9x the
Monte Carlo noise floor; nearly all of it comes from the emissivity (1/emissivity and its product
with the pixel signal linearised over the whole range). Conditioned on the emissivity
(``evaluate(v, "exact", condition_on="auto")``: 4 equal-probability strata, the graph replayed per
stratum, the mixture's law; what ``sls-uq mlx90640 --method exact`` does) it is 1.6e-4 degC, within
the noise floor (1.7e-4 .. 3.5e-4 for the seeds tested), 4.3e-5 against the qmc reference (pixels
401, 0 and a corrected broken pixel too: tests/test_mlx90640.py). Mean and std agree to ~1e-5 degC.

Cost on floats (2 shared cores): one pixel ~0.1 ms (frame as an ndarray; ~0.25 ms as a list of 834
floats, mostly the frame check), one subpage of 768 pixels ~0.4 ms, the full image from 2 frames
~0.6 ms; the exact method for pixel 400 with 2 uncertain inputs ~5 ms unconditioned, ~4x that
conditioned on the emissivity (all 768 pixels at once: ``sls_uq_monitor.pixel_batch``; times on
this machine: ``python -m sls_uq_monitor.bench_mlx90640``).

Not implemented: MLX90640_GetImage (3.4.4), the I2C/configuration functions (2, 3.1, 3.3). The
parameters are the exact values of the EEPROM fields (whatever rounding the manufacturer's library
applies when storing them is not reproduced; the reference matches to 2.3e-4 degC regardless).
"""
from __future__ import annotations

import copy
import dataclasses
import os
from importlib import resources

import numpy as np

__all__ = ["Mlx90640Error", "Mlx90640Params", "extract_parameters", "load_eeprom", "load_frames",
           "load_reference_temperatures", "data_path", "validate_frame", "vdd", "ta",
           "pixel_temperature", "object_temperatures", "temperatures", "pixel_subpage",
           "EEPROM_WORDS", "FRAME_WORDS", "PIXELS", "ROWS", "COLUMNS", "TA_SHIFT",
           "REFERENCE_DIR"]

EEPROM_WORDS = 832
FRAME_WORDS = 834
ROWS, COLUMNS = 24, 32
PIXELS = ROWS * COLUMNS
TA_SHIFT = 8.0                 # degC, reflected temperature Tr = Ta - 8 in open air (3.4.3)
EE_BASE = 0x2400
RAM_BASE = 0x0400
# frame word indices (RAM address - 0x0400)
_W_VBE = 0x0700 - RAM_BASE       # 768
_W_CP0 = 0x0708 - RAM_BASE       # 776
_W_GAIN = 0x070A - RAM_BASE      # 778
_W_PTAT = 0x0720 - RAM_BASE      # 800
_W_CP1 = 0x0728 - RAM_BASE       # 808
_W_VDD = 0x072A - RAM_BASE       # 810
_W_CTRL = 832
_W_SUBPAGE = 833

#: the read-only reference folder (the device's data and the library's temperatures)
REFERENCE_DIR = "/work/shared/reference/mlx90640"
_DATA_FILES = {"eeprom": "eeprom-words.csv", "frames": "raw-subpage-frames.csv",
               "reference": "reference-temperatures-eps095.csv"}


class Mlx90640Error(ValueError):
    """Invalid EEPROM, frame or argument (the message names the word / address)."""


# --------------------------------------------------------------------------------------------
# data files
# --------------------------------------------------------------------------------------------

def data_path(name="eeprom", path=None):
    """Path of a data file: ``path`` if given (a user file), else the packaged copy of the default
    device (``sls_thermal_plant/data/mlx90640/``; the copies of the reference folder's files).
    ``name``: "eeprom" | "frames" | "reference"."""
    if path is not None:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise Mlx90640Error(f"data file {path!r} does not exist")
        return path
    if name not in _DATA_FILES:
        raise Mlx90640Error(f"unknown data file {name!r}; choose one of {sorted(_DATA_FILES)}")
    return str(resources.files("sls_thermal_plant").joinpath("data", "mlx90640", _DATA_FILES[name]))


def _read_ints(path):
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            try:
                rows.append([int(tok) for tok in line.replace(",", " ").split()])
            except ValueError as exc:
                raise Mlx90640Error(f"{path}: not a list of integers: {exc}") from None
    return rows


def load_eeprom(path=None):
    """The 832 EEPROM words (int array) of ``path`` or the default device."""
    rows = _read_ints(data_path("eeprom", path))
    return np.array([w for r in rows for w in r], dtype=np.int64)


def load_frames(path=None):
    """The raw frames, shape (n, 834) int array (the default file: subpage 1, then subpage 0)."""
    rows = _read_ints(data_path("frames", path))
    return [np.array(r, dtype=np.int64) for r in rows]


def load_reference_temperatures(path=None):
    """The manufacturer's library's To of every pixel (768 floats, degC) for the default frames."""
    p = data_path("reference", path)
    arr = np.loadtxt(p, delimiter=",", comments="#")
    out = np.full(PIXELS, np.nan)
    out[arr[:, 0].astype(int)] = arr[:, 1]
    return out


# --------------------------------------------------------------------------------------------
# 11.1 Restoring calibration data from EEPROM
# --------------------------------------------------------------------------------------------

def _s(v, bits):
    """Two's complement of a ``bits``-wide field (ints or int arrays)."""
    v = np.asarray(v, dtype=np.int64)
    out = np.where(v >= (1 << (bits - 1)), v - (1 << bits), v)
    return out if out.ndim else int(out)


def _ro(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class Mlx90640Params:
    """Calibration parameters of one device (datasheet 11.1); arrays are read-only, length 768,
    index = row * 32 + column. ``calibrationModeEE``: 1 = calibrated in chess pattern, 0 =
    interleaved (the convention of ``MLX90640_GetCurMode``). ``ct``/``ksTo``/``alphaCorrR``: the 4
    temperature ranges (degC, 1/K, 1)."""
    kVdd: float
    vdd25: float
    KvPTAT: float
    KtPTAT: float
    vPTAT25: float
    alphaPTAT: float
    gainEE: float
    tgc: float
    cpKv: float
    cpKta: float
    resolutionEE: int
    calibrationModeEE: int
    KsTa: float
    ksTo: tuple
    ct: tuple
    alphaCorrR: tuple
    cpAlpha: tuple
    cpOffset: tuple
    ilChessC: tuple
    alpha: np.ndarray
    offset: np.ndarray
    kta: np.ndarray
    kv: np.ndarray
    brokenPixels: tuple
    outlierPixels: tuple


def _check_words(words, n, what):
    try:
        arr = np.asarray(words)
    except Exception as exc:  # pragma: no cover - exotic input
        raise Mlx90640Error(f"{what}: not an array of words ({exc})") from None
    if arr.ndim != 1 or arr.shape[0] != n:
        raise Mlx90640Error(f"{what}: expected {n} words, got shape {arr.shape}")
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise Mlx90640Error(f"{what}: words must be integers 0..0xFFFF, got dtype {arr.dtype}")
    bad = ~np.isfinite(arr.astype(float)) | (arr != np.round(arr)) | (arr < 0) | (arr > 0xFFFF)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise Mlx90640Error(f"{what}: word {i} = {arr[i]!r} is not an integer in 0..0xFFFF")
    return arr.astype(np.int64)


def _neighbours8(p):
    r, c = divmod(p, COLUMNS)
    out = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if (dr or dc) and 0 <= r + dr < ROWS and 0 <= c + dc < COLUMNS:
                out.append((r + dr) * COLUMNS + c + dc)
    return out


def extract_parameters(eeprom):
    """:class:`Mlx90640Params` from the 832 EEPROM words (0x2400..0x273F); validates them."""
    ee = _check_words(eeprom, EEPROM_WORDS, "EEPROM")

    def E(addr):
        return int(ee[addr - EE_BASE])

    def err(addr, msg):
        raise Mlx90640Error(f"EEPROM word 0x{addr:04X} (index {addr - EE_BASE}) = 0x{E(addr):04X}: {msg}")

    if E(0x240A) & 0x0040:
        err(0x240A, "device-select bit 6 is set: not a MLX90640 EEPROM (MLX90640_ExtractParameters -7)")

    # 11.1.1 Vdd
    kVdd = _s(E(0x2433) >> 8, 8) * 32
    vdd25 = ((E(0x2433) & 0xFF) - 256) * 32 - 8192
    if kVdd == 0:
        err(0x2433, "kVdd = 0 (divisor of the Vdd calculation)")
    # 11.1.2 Ta
    KvPTAT = _s(E(0x2432) >> 10, 6) / 2**12
    KtPTAT = _s(E(0x2432) & 0x3FF, 10) / 2**3
    if KtPTAT == 0:
        err(0x2432, "KtPTAT = 0 (divisor of the Ta calculation)")
    vPTAT25 = _s(E(0x2431), 16)
    alphaPTAT = (E(0x2410) >> 12) / 4 + 8
    # 11.1.7 gain
    gainEE = _s(E(0x2430), 16)
    if gainEE == 0:
        err(0x2430, "GAIN = 0 (every pixel would read 0)")
    # 11.1.12 resolution, chess/interleave
    resolutionEE = (E(0x2438) >> 12) & 0x3
    calibrationModeEE = 0 if E(0x240A) & 0x0800 else 1
    # 11.1.8 KsTa, 11.1.11 TGC
    KsTa = _s(E(0x243C) >> 8, 8) / 2**13
    tgc = _s(E(0x243C) & 0xFF, 8) / 2**5
    # 11.1.9 corner temperatures and KsTo
    w = E(0x243F)
    step = ((w >> 12) & 0x3) * 10
    ct3 = ((w >> 4) & 0xF) * step
    ct4 = ((w >> 8) & 0xF) * step + ct3
    ct = (-40.0, 0.0, float(ct3), float(ct4))
    if not (ct[1] < ct[2] < ct[3]):
        err(0x243F, f"corner temperatures not increasing: CT = {ct}")
    ksToScale = (w & 0xF) + 8
    ksTo = (_s(E(0x243D) & 0xFF, 8) / 2**ksToScale, _s(E(0x243D) >> 8, 8) / 2**ksToScale,
            _s(E(0x243E) & 0xFF, 8) / 2**ksToScale, _s(E(0x243E) >> 8, 8) / 2**ksToScale)
    r1 = 1.0 / (1.0 + ksTo[0] * (ct[1] - ct[0]))
    r3 = 1.0 + ksTo[1] * (ct[2] - ct[1])
    r4 = r3 * (1.0 + ksTo[2] * (ct[3] - ct[2]))
    alphaCorrR = (r1, 1.0, r3, r4)
    if not all(np.isfinite(alphaCorrR)) or min(alphaCorrR) <= 0:
        err(0x243D, f"range sensitivity corrections alphaCorrR = {alphaCorrR} not all > 0 (KsTo / CT)")
    # 11.1.5 Kv, 11.1.6 Kta (by row/column parity; 1-based "odd" rows are 0-based even rows)
    kvScale = (E(0x2438) >> 8) & 0xF
    ktaScale1 = ((E(0x2438) >> 4) & 0xF) + 8
    ktaScale2 = E(0x2438) & 0xF
    w34 = E(0x2434)
    # split = 2 * (row % 2) + column % 2 (0-based)
    kvRC = [_s((w34 >> 12) & 0xF, 4), _s((w34 >> 4) & 0xF, 4), _s((w34 >> 8) & 0xF, 4), _s(w34 & 0xF, 4)]
    ktaRC = [_s(E(0x2436) >> 8, 8), _s(E(0x2437) >> 8, 8), _s(E(0x2436) & 0xFF, 8), _s(E(0x2437) & 0xFF, 8)]
    # 11.1.10 compensation pixel
    alphaScaleCP = (E(0x2420) >> 12) + 27
    cpAlpha0 = (E(0x2439) & 0x3FF) / 2**alphaScaleCP
    cpAlpha1 = cpAlpha0 * (1 + _s(E(0x2439) >> 10, 6) / 2**7)
    if cpAlpha0 <= 0 or cpAlpha1 <= 0:
        err(0x2439, "compensation-pixel alpha <= 0")
    cpOff0 = _s(E(0x243A) & 0x3FF, 10)
    cpOff1 = cpOff0 + _s(E(0x243A) >> 10, 6)
    cpKv = _s(E(0x243B) >> 8, 8) / 2**kvScale
    cpKta = _s(E(0x243B) & 0xFF, 8) / 2**ktaScale1
    # chess / interleave constants
    w35 = E(0x2435)
    ilChessC = (_s(w35 & 0x3F, 6) / 2**4, _s((w35 >> 6) & 0x1F, 5) / 2, _s(w35 >> 11, 5) / 2**3)

    # per-pixel words
    pix = ee[0x40:]
    p = np.arange(PIXELS)
    row, col = p // COLUMNS, p % COLUMNS
    # 11.1.3 offset
    occRow = np.array([_s((E(0x2412 + i // 4) >> (4 * (i % 4))) & 0xF, 4) for i in range(ROWS)])
    occCol = np.array([_s((E(0x2418 + i // 4) >> (4 * (i % 4))) & 0xF, 4) for i in range(COLUMNS)])
    offsetAvg = _s(E(0x2411), 16)
    w10 = E(0x2410)
    occScaleRow, occScaleCol, occScaleRem = (w10 >> 8) & 0xF, (w10 >> 4) & 0xF, w10 & 0xF
    offset = (offsetAvg + occRow[row] * 2**occScaleRow + occCol[col] * 2**occScaleCol
              + _s(pix >> 10, 6) * 2**occScaleRem)
    # 11.1.4 alpha
    accRow = np.array([_s((E(0x2422 + i // 4) >> (4 * (i % 4))) & 0xF, 4) for i in range(ROWS)])
    accCol = np.array([_s((E(0x2428 + i // 4) >> (4 * (i % 4))) & 0xF, 4) for i in range(COLUMNS)])
    w20 = E(0x2420)
    alphaScale = (w20 >> 12) + 30
    accScaleRow, accScaleCol, accScaleRem = (w20 >> 8) & 0xF, (w20 >> 4) & 0xF, w20 & 0xF
    alphaRef = E(0x2421)
    alpha = (alphaRef + accRow[row] * 2**accScaleRow + accCol[col] * 2**accScaleCol
             + _s((pix >> 4) & 0x3F, 6) * 2**accScaleRem) / 2.0**alphaScale
    split = 2 * (row % 2) + col % 2
    kv = np.array(kvRC, dtype=float)[split] / 2**kvScale
    kta = (np.array(ktaRC, dtype=float)[split] + _s((pix >> 1) & 0x7, 3) * 2**ktaScale2) / 2**ktaScale1

    # bad pixels (table 10 notes 1..3)
    broken = tuple(int(i) for i in np.flatnonzero(pix == 0))
    outlier = tuple(int(i) for i in np.flatnonzero((pix & 1) == 1))
    bad = sorted(set(broken) | set(outlier))
    if len(bad) > 4:
        raise Mlx90640Error(f"EEPROM pixel words 0x2440..0x273F: {len(broken)} broken (word 0x0000) and "
                            f"{len(outlier)} outlier (bit 0) pixels, more than the 4 deviating pixels allowed "
                            f"(broken {list(broken)}, outliers {list(outlier)})")
    for i in bad:
        for j in _neighbours8(i):
            if j in bad and j > i:
                raise Mlx90640Error(
                    f"EEPROM pixel words 0x{0x2440 + i:04X} and 0x{0x2440 + j:04X}: adjacent deviating pixels "
                    f"{i} and {j} (broken/outlier pixels must not be neighbours)")
    ok = np.ones(PIXELS, bool)
    ok[list(broken)] = False
    alpha_cmp = alpha - tgc * np.where(((row % 2) ^ (col % 2)) == 1, cpAlpha1, cpAlpha0)
    badalpha = np.flatnonzero(ok & (alpha_cmp <= 0))
    if badalpha.size:
        i = int(badalpha[0])
        raise Mlx90640Error(f"EEPROM word 0x{0x2440 + i:04X} (pixel {i}, with 0x2420/0x2421 and the ACC rows/columns "
                            f"0x2422..0x242F): sensitivity alpha = {alpha_cmp[i]:.4g} is not > 0")
    return Mlx90640Params(
        kVdd=float(kVdd), vdd25=float(vdd25), KvPTAT=KvPTAT, KtPTAT=KtPTAT, vPTAT25=float(vPTAT25),
        alphaPTAT=alphaPTAT, gainEE=float(gainEE), tgc=tgc, cpKv=cpKv, cpKta=cpKta,
        resolutionEE=int(resolutionEE), calibrationModeEE=calibrationModeEE, KsTa=KsTa, ksTo=ksTo,
        ct=ct, alphaCorrR=alphaCorrR, cpAlpha=(cpAlpha0, cpAlpha1), cpOffset=(float(cpOff0), float(cpOff1)),
        ilChessC=ilChessC, alpha=_ro(alpha), offset=_ro(offset), kta=_ro(kta), kv=_ro(kv),
        brokenPixels=broken, outlierPixels=outlier)


# --------------------------------------------------------------------------------------------
# frame words: validation and decoding (works on floats, sample arrays and uncertain values)
# --------------------------------------------------------------------------------------------

def _is_uncertain(x):
    return hasattr(x, "_o") and hasattr(x, "mean") and hasattr(x, "std") and not isinstance(x, np.ndarray)


def _nominal(x):
    """A constant that decides the two's-complement branch of a word: the value itself for
    numbers and sample arrays, the mean for an uncertain value (refused near the wrap-around)."""
    if _is_uncertain(x):
        m, s = float(x.mean()), float(x.std())
        if abs(m - 32767.5) < 10.0 * s:
            raise Mlx90640Error(f"uncertain frame word (mean {m:.6g}, std {s:.3g}) reaches the two's-complement "
                                "wrap-around at 32767.5; decode it before passing it in")
        return m
    return x


def _signed(w):
    """Two's complement of a 16-bit frame word, for numbers, arrays and uncertain values."""
    return w - np.where(np.asarray(_nominal(w)) > 32767.5, 65536.0, 0.0)


def _const_word(words, i, what):
    w = words[i]
    if _is_uncertain(w):
        raise Mlx90640Error(f"frame word {i} ({what}) must be a constant, got an uncertain value")
    a = np.asarray(w)
    if a.ndim != 0 or not np.isfinite(a) or a != np.round(a) or not (0 <= a <= 0xFFFF):
        raise Mlx90640Error(f"frame word {i} ({what}) = {w!r} is not an integer in 0..0xFFFF")
    return int(a)


def validate_frame(frame):
    """Checks a raw subpage frame (834 words; entries may be floats, sample arrays or uncertain
    values except the control register and subpage words) and returns (control register,
    subpage). Raises :class:`Mlx90640Error` naming the offending word."""
    try:
        n = len(frame)
    except TypeError:
        raise Mlx90640Error(f"frame: expected a sequence of {FRAME_WORDS} words, got {type(frame).__name__}") from None
    if n != FRAME_WORDS:
        raise Mlx90640Error(f"frame: expected {FRAME_WORDS} words (768 pixels, 64 auxiliary, control "
                            f"register, subpage), got {n}")
    ctrl = _const_word(frame, _W_CTRL, "control register 1")
    sub = _const_word(frame, _W_SUBPAGE, "subpage number")
    if sub not in (0, 1):
        raise Mlx90640Error(f"frame word {_W_SUBPAGE} (subpage number) = {sub}, must be 0 or 1")
    plain = isinstance(frame, np.ndarray) and frame.dtype != object
    if not plain:
        try:        # all entries plain numbers: one vectorised check
            arr = np.array(frame, dtype=float)
            plain = arr.shape == (FRAME_WORDS,)
        except Exception:   # uncertain values / sample arrays among the words
            plain = False
    else:
        arr = frame.astype(float)
    if plain:
        bad = ~np.isfinite(arr) | (arr < -0.5) | (arr > 0xFFFF + 0.5)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise Mlx90640Error(f"frame word {i} = {frame[i]!r} is outside 0..0xFFFF")
        return ctrl, sub
    # mixed entries (numbers, sample arrays, uncertain values): the mean of an uncertain word,
    # every sample of an array, must lie in 0..0xFFFF (within the +-0.5 of quantisation)
    for i in range(FRAME_WORDS - 2):
        w = frame[i]
        if isinstance(w, (int, float, np.integer, np.floating)) and not isinstance(w, bool):
            v = float(w)
            if np.isfinite(v) and -0.5 <= v <= 0xFFFF + 0.5:
                continue
        v = np.asarray(float(w.mean()) if _is_uncertain(w) else w, dtype=float)
        if not np.all(np.isfinite(v)) or np.any(v < -0.5) or np.any(v > 0xFFFF + 0.5):
            raise Mlx90640Error(f"frame word {i} = {w!r} is outside 0..0xFFFF")
    return ctrl, sub


def _mode(ctrl, pattern):
    if pattern is None:
        return 1 if ctrl & 0x1000 else 0
    if pattern == "chess":
        return 1
    if pattern == "interleaved":
        return 0
    raise Mlx90640Error(f"pattern must be None, 'chess' or 'interleaved', got {pattern!r}")


def pixel_subpage(pixel, mode=1):
    """Subpage in which ``pixel`` (int or int array) is measured: chess (mode 1) or interleaved (0)."""
    pixel = np.asarray(pixel)
    il = (pixel // COLUMNS) % 2
    return il ^ (pixel % 2) if mode == 1 else il


# --------------------------------------------------------------------------------------------
# 11.2 temperature calculation
# --------------------------------------------------------------------------------------------

def _vdd(params, words, ctrl):
    res_corr = 2.0**params.resolutionEE / 2.0**((ctrl >> 10) & 0x3)           # 11.2.1
    return (res_corr * _signed(words[_W_VDD]) - params.vdd25) / params.kVdd + 3.3  # 11.2.2.1


def _ta(params, words, vdd_v):
    ptat = _signed(words[_W_PTAT])
    ptat_art = ptat / (ptat * params.alphaPTAT + _signed(words[_W_VBE])) * 2.0**18
    return (ptat_art / (1.0 + params.KvPTAT * (vdd_v - 3.3)) - params.vPTAT25) / params.KtPTAT + 25.0


def vdd(params, frame):
    """Supply voltage (V) of a frame (datasheet 11.2.2.1)."""
    ctrl, _ = validate_frame(frame)
    return _vdd(params, frame, ctrl)


def ta(params, frame):
    """Ambient (sensor) temperature Ta (degC) of a frame (datasheet 11.2.2.2)."""
    ctrl, _ = validate_frame(frame)
    return _ta(params, frame, _vdd(params, frame, ctrl))


class _Aux:
    """Frame-level quantities shared by the pixels of a subpage (may be uncertain)."""

    def __init__(self, params, words, ctrl, sub, mode, emissivity, tr):
        p = params
        self.sub, self.mode = sub, mode
        self.vdd = _vdd(p, words, ctrl)
        self.ta = _ta(p, words, self.vdd)
        self.kgain = p.gainEE / _signed(words[_W_GAIN])                           # 11.2.2.3
        dta, dv = self.ta - 25.0, self.vdd - 3.3
        self.dta, self.dv = dta, dv
        cp_off1 = p.cpOffset[1] + (p.ilChessC[0] if mode != p.calibrationModeEE else 0.0)
        cp_off = cp_off1 if sub == 1 else p.cpOffset[0]
        cp_word = words[_W_CP1] if sub == 1 else words[_W_CP0]
        # 11.2.2.6 compensation pixel of this subpage
        self.pix_os_cp = (_signed(cp_word) * self.kgain
                          - cp_off * (1.0 + p.cpKta * dta) * (1.0 + p.cpKv * dv))
        self.cp_alpha = p.cpAlpha[sub]
        self.tak4 = None
        self._set_emissivity(emissivity, tr)

    def _set_emissivity(self, emissivity, tr):
        self.emissivity = emissivity
        self.tr = self.ta - TA_SHIFT if tr is None else tr
        # 1/emissivity once: an uncertain emissivity is then linearised once, not twice
        self.inv_em = 1.0 / emissivity
        if self.tak4 is None:       # (after 1/emissivity: the order the values are created in)
            self.tak4 = (self.ta + 273.15) ** 4
        trk4 = (self.tr + 273.15) ** 4
        self.ta_r = trk4 - (trk4 - self.tak4) * self.inv_em                        # 11.2.2.9

    def with_emissivity(self, emissivity, tr):
        """The same frame's quantities for another emissivity / reflected temperature: the ones
        that do not depend on them (Vdd, Ta, gain, compensation pixel -- uncertain and costly when
        the auxiliary words are) are these very values, only 1/emissivity and Ta_r recomputed
        (the conditioned strata: as ``core.condition.replay`` reuses every node the stratified
        source does not reach)."""
        out = copy.copy(self)
        out._set_emissivity(emissivity, tr)
        return out


def _g_range(params, t):
    """alphaCorrR_x (1 + KsTo_x (t - CT_x)) of the range x containing t, continuous piecewise
    linear in t, written without branches (np.minimum / np.maximum)."""
    k, ct, r = params.ksTo, params.ct, params.alphaCorrR
    return (1.0 + r[0] * k[0] * np.minimum(t - ct[1], 0.0)
            + k[1] * (np.minimum(np.maximum(t, ct[1]), ct[2]) - ct[1])
            + r[2] * k[2] * (np.minimum(np.maximum(t, ct[2]), ct[3]) - ct[2])
            + r[3] * k[3] * np.maximum(t - ct[3], 0.0))


def _to_core(params, aux, raw, alpha, offset, kta, kv, il, conv):
    """To of pixel(s) with constants (alpha, offset, kta, kv, ilPattern, conversionPattern);
    ``raw`` is the signed pixel word. Arithmetic only: scalars, arrays or uncertain values."""
    p = params
    pix = raw * aux.kgain                                                           # 11.2.2.3
    pix = pix - offset * (1.0 + kta * aux.dta) * (1.0 + kv * aux.dv)               # 11.2.2.5
    if aux.mode != p.calibrationModeEE:                                             # constant branch
        pix = pix + p.ilChessC[2] * (2.0 * il - 1.0) - p.ilChessC[1] * conv
    v_ir = pix * aux.inv_em                                                         # emissivity
    v_ir = v_ir - p.tgc * aux.pix_os_cp                                             # 11.2.2.7
    a = (alpha - p.tgc * aux.cp_alpha) * (1.0 + p.KsTa * aux.dta)                  # 11.2.2.8
    ks2 = p.ksTo[1]
    sx = ks2 * (a ** 3 * v_ir + a ** 4 * aux.ta_r) ** 0.25
    to = (v_ir / (a * (1.0 - ks2 * 273.15) + sx) + aux.ta_r) ** 0.25 - 273.15
    return (v_ir / (a * _g_range(p, to)) + aux.ta_r) ** 0.25 - 273.15          # extended ranges


def _pixel_consts(params, pixel):
    il = (pixel // COLUMNS) % 2
    c = pixel % 4
    conv = {0: 0, 1: -1, 2: 0, 3: 1}[c] * (1 - 2 * il)
    return params.alpha[pixel], params.offset[pixel], params.kta[pixel], params.kv[pixel], float(il), float(conv)


def _bad_neighbours(params, pixel, mode):
    """Valid neighbours measured in the same subpage (chess: diagonals, interleaved: same row)."""
    r, c = divmod(pixel, COLUMNS)
    cand = [(-1, -1), (-1, 1), (1, -1), (1, 1)] if mode == 1 else [(0, -1), (0, 1)]
    bad = set(params.brokenPixels) | set(params.outlierPixels)
    out = [(r + dr) * COLUMNS + c + dc for dr, dc in cand
           if 0 <= r + dr < ROWS and 0 <= c + dc < COLUMNS and (r + dr) * COLUMNS + c + dc not in bad]
    if not out:  # pragma: no cover - the adjacency rule leaves a neighbour
        raise Mlx90640Error(f"pixel {pixel}: no valid neighbour to correct it from")
    return out


def _check_pixel(pixel):
    if isinstance(pixel, bool) or not isinstance(pixel, (int, np.integer)) or not 0 <= pixel < PIXELS:
        raise Mlx90640Error(f"pixel must be an integer 0..767, got {pixel!r}")
    return int(pixel)


def pixel_temperature(params, frame_words, pixel, emissivity=0.95, tr=None, *, pattern=None, correct_bad=True):
    """Object temperature To (degC) of one pixel from a raw subpage frame (scalar path).

    ``frame_words``: the 834 words as a sequence; any word except the control register (832) and
    the subpage number (833) may be a float, a numpy sample array (broadcast) or an uncertain
    value. ``emissivity`` and ``tr`` (degC, default Ta - 8) may be uncertain too. The pixel must
    be measured in the frame's subpage (see :func:`pixel_subpage`). A broken/outlier pixel is
    replaced by the mean of its same-subpage neighbours (``correct_bad``)."""
    pixel = _check_pixel(pixel)
    ctrl, sub = validate_frame(frame_words)
    mode = _mode(ctrl, pattern)
    if int(pixel_subpage(pixel, mode)) != sub:
        raise Mlx90640Error(f"pixel {pixel} is not measured in subpage {sub} "
                            f"({'chess' if mode else 'interleaved'} pattern)")
    aux = _Aux(params, frame_words, ctrl, sub, mode, emissivity, tr)
    bad = set(params.brokenPixels) | set(params.outlierPixels)
    if correct_bad and pixel in bad:
        nb = _bad_neighbours(params, pixel, mode)
        total = 0.0
        for j in nb:
            total = total + _to_core(params, aux, _signed(frame_words[j]), *_pixel_consts(params, j))
        return total / len(nb)
    return _to_core(params, aux, _signed(frame_words[pixel]), *_pixel_consts(params, pixel))


def object_temperatures(params, frame, emissivity=0.95, tr=None, *, pattern=None, correct_bad=True):
    """Vectorised path: To (degC) of all 768 pixels from one raw subpage frame of float/int words
    (shape (834,), or (n, 834) for n frames/samples; emissivity / tr of shape () or (n,), a single
    frame is then repeated n times); pixels of the other subpage are NaN. Returns an array of
    shape (768,) or (n, 768)."""
    fr = np.asarray(frame, dtype=float)
    em = np.asarray(emissivity, dtype=float)
    trv = None if tr is None else np.asarray(tr, dtype=float)
    if fr.ndim == 1 and (em.ndim or (trv is not None and trv.ndim)):
        # one frame, n emissivities / reflected temperatures: n copies of the frame
        n = np.broadcast_shapes(em.shape, () if trv is None else trv.shape)
        if len(n) != 1:
            raise Mlx90640Error(f"emissivity / tr: expected scalars or shape (n,), got {em.shape}, "
                                f"{None if trv is None else trv.shape}")
        fr = np.broadcast_to(fr, n + fr.shape)
    if fr.ndim == 1:
        ctrl, sub = validate_frame(fr)
    elif fr.ndim == 2:
        ctrl, sub = validate_frame(fr[0])
        for k in range(1, fr.shape[0]):
            if tuple(validate_frame(fr[k])) != (ctrl, sub):
                raise Mlx90640Error(f"frame {k}: control register / subpage differ from frame 0")
    else:
        raise Mlx90640Error(f"frame: expected shape (834,) or (n, 834), got {fr.shape}")
    mode = _mode(ctrl, pattern)
    w = fr.T                                     # (834,) or (834, n): words along axis 0
    aux = _Aux(params, w, ctrl, sub, mode, em, trv)
    p = np.arange(PIXELS)
    il = ((p // COLUMNS) % 2).astype(float)
    conv = np.array([0.0, -1.0, 0.0, 1.0])[p % 4] * (1.0 - 2.0 * il)
    shape = (PIXELS,) + (1,) * (w.ndim - 1)
    with np.errstate(invalid="ignore"):   # pixels of the other subpage may give NaN; masked below
        to = _to_core(params, aux, _signed(w[:PIXELS]), params.alpha.reshape(shape),
                      params.offset.reshape(shape), params.kta.reshape(shape), params.kv.reshape(shape),
                      il.reshape(shape), conv.reshape(shape))
    to = np.array(np.broadcast_to(to, np.broadcast_shapes(to.shape, (PIXELS,) + np.shape(w)[1:])))
    mine = pixel_subpage(p, mode) == sub
    if correct_bad:
        for b in sorted(set(params.brokenPixels) | set(params.outlierPixels)):
            if mine[b]:
                to[b] = np.mean([to[j] for j in _bad_neighbours(params, b, mode)], axis=0)
    to[~mine] = np.nan
    return to.T


def temperatures(params, frames, emissivity=0.95, tr=None, *, pattern=None, correct_bad=True):
    """Full 24x32 To image (degC) from two subpage frames (one of each subpage, any order): each
    pixel comes from the frame of its subpage, with that frame's Ta (Tr default: that frame's
    Ta - 8 degC). Float words only (the vectorised path); for uncertain words use
    :func:`pixel_temperature` per pixel. Returns a (24, 32) float array."""
    if len(frames) != 2:
        raise Mlx90640Error(f"temperatures: expected 2 subpage frames, got {len(frames)}")
    out = np.full(PIXELS, np.nan)
    subs = []
    for fr in frames:
        t = object_temperatures(params, fr, emissivity, tr, pattern=pattern, correct_bad=correct_bad)
        _, sub = validate_frame(np.asarray(fr, dtype=float))
        subs.append(sub)
        ok = np.isfinite(t)
        out[ok] = t[ok]
    if sorted(subs) != [0, 1]:
        raise Mlx90640Error(f"temperatures: need one frame of each subpage, got subpages {subs}")
    return out.reshape(ROWS, COLUMNS)
