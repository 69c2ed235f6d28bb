r"""The radio between two robots: ``[network.radio]``, a position-driven packet error model.

A message from one agent to another crosses a radio link whose loss depends on where the two
robots are, as in the emulators robotics researchers use for this (Mininet-WiFi's wmediumd,
EMANE, ns-3: docs/radio.md):

- **log-distance path loss** (Rappaport, *Wireless Communications*, 2nd ed., eq. 4.68; ns-3's
  ``LogDistancePropagationLossModel``), with a reference distance :math:`d_0` = 1 m:

  .. math:: PL(d) = PL_0 + 10\,n \log_{10}(\max(d, d_0) / d_0) + X,

  :math:`PL_0` the ``reference_loss_db`` (default: free space at :math:`d_0`,
  :math:`20 \log_{10}(4\pi d_0 f / c)`), :math:`n` the ``path_loss_exponent`` and :math:`X` the
  shadowing (below);
- the **SNR** :math:`= P_{tx} - PL(d) - N` (dB), :math:`N` the ``noise_floor_dbm``;
- the **packet error rate** of a frame of :math:`L` bytes: for ``error_model = "bpsk"``
  (uncoded BPSK over AWGN, Proakis, *Digital Communications*, eq. 5.2-5), :math:`BER =
  \tfrac12 \mathrm{erfc}(\sqrt{\gamma})` with :math:`\gamma` the SNR as a ratio, and
  :math:`PER = 1 - (1 - BER)^{8L}`; for ``"table"``, a measured curve ``[[snr_db, per], ...]``
  interpolated linearly in SNR dB and clamped to its end values.

:math:`L` is the message's encoded size plus ``overhead_bytes``, the headers it crosses
(:data:`DEFAULT_OVERHEAD_BYTES`). The **shadowing** :math:`X` is :math:`\sigma` (``shadowing_db``)
times a seeded Gaussian random field of unit variance over the plane, evaluated at the link's
midpoint, with correlation :math:`\exp(-|x - y|^2 / 2\ell^2)`, :math:`\ell` =
``shadowing_distance_m``: the sum of :data:`SHADOWING_FEATURES` random cosines (Rahimi and
Recht's random Fourier features), so two links through the same place see about the same
obstacles, and a run is the same on every machine.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from common import roster
from common.scenario_values import _is_finite_number

#: Speed of light, m/s.
C_M_S = 299_792_458.0
#: Reference distance of the path loss, metres (closer ends count as this far).
D0_M = 1.0
#: The headers a message crosses between two robots, bytes: IEEE 802.11 MAC header and FCS (28),
#: LLC/SNAP (8), IPv4 (20), TCP with the timestamp option (32) and Zenoh's frame and message
#: header (about 8).
DEFAULT_OVERHEAD_BYTES = 96
#: The part of those headers below IP (802.11 MAC header and FCS, LLC/SNAP): what the packet
#: plane adds to an IP packet's length to make its frame (the packet carries the rest itself).
LINK_LAYER_BYTES = 36
#: Random cosines summed for the shadowing field (its marginal is Gaussian to within a few %).
SHADOWING_FEATURES = 64
ERROR_MODELS = ("bpsk", "table")
MODELS = ("log-distance",)

#: ``(default, low, high, unit)`` of each number of ``[network.radio]``.
RANGES = {
    "frequency_ghz": (2.4, 0.1, 100.0, "GHz: from 0.1 GHz d0 = 1 m is in the far field"),
    "tx_power_dbm": (20.0, -50.0, 60.0, "dBm"),
    "path_loss_exponent": (3.0, 1.0, 8.0, "dimensionless"),
    "noise_floor_dbm": (-94.0, -200.0, 0.0, "dBm: kTB of 20 MHz, -101 dBm, plus a 7 dB noise figure"),
    "shadowing_db": (0.0, 0.0, 30.0, "dB"),
    "shadowing_distance_m": (10.0, 0.01, 1e6, "m"),
}
REFERENCE_LOSS_RANGE = (0.0, 200.0)
#: ``range_m``: where a state's PER is 0.5, in place of ``tx_power_dbm`` (metres).
RANGE_M_RANGE = (D0_M, 1e6)
#: The SNRs a measured table may name, dB.
TABLE_SNR_RANGE = (-1000.0, 1000.0)
OVERHEAD_RANGE = (0, 65_535)
MAX_TABLE_ROWS = 1000


def typical_state_bytes() -> int:
    """The encoded size of an agent's state with every field set: what most agent-to-agent
    messages are (``triseek radio``'s default frame, and the frame ``range_m`` is of)."""
    from common import messages

    return len(messages.encode(messages.State("1", 123456, 12345, 1234.5, (101.234567, -55.123456), 0.987654321,
                                              (0.0123456789, -0.0234567891), 1234.5, (0.123456, -0.654321))))


def free_space_loss_db(frequency_ghz: float, distance_m: float = D0_M) -> float:
    r"""Friis' free-space loss :math:`20 \log_{10}(4\pi d f / c)`, dB."""
    return 20.0 * math.log10(4.0 * math.pi * distance_m * frequency_ghz * 1e9 / C_M_S)


def bpsk_ber(snr_db: float) -> float:
    r""":math:`\tfrac12 \mathrm{erfc}(\sqrt{\gamma})`, :math:`\gamma = 10^{SNR/10}`."""
    return 0.5 * math.erfc(math.sqrt(10.0 ** (snr_db / 10.0)))


@dataclass(frozen=True)
class Radio:
    """A validated ``[network.radio]`` (every field documented in the module docstring)."""

    frequency_ghz: float = RANGES["frequency_ghz"][0]
    tx_power_dbm: float = RANGES["tx_power_dbm"][0]
    path_loss_exponent: float = RANGES["path_loss_exponent"][0]
    reference_loss_db: float | None = None  # None: free space at D0_M
    noise_floor_dbm: float = RANGES["noise_floor_dbm"][0]
    shadowing_db: float = RANGES["shadowing_db"][0]
    shadowing_distance_m: float = RANGES["shadowing_distance_m"][0]
    error_model: str = "bpsk"
    table: tuple[tuple[float, float], ...] = ()
    overhead_bytes: int = DEFAULT_OVERHEAD_BYTES
    model: str = "log-distance"
    #: given instead of the power: the distance where a typical state's PER is 0.5 (the power is
    #: then what puts it there, :func:`power_for_range`)
    range_m: float | None = None

    @property
    def pl0_db(self) -> float:
        """:math:`PL_0`, the loss at the reference distance, dB."""
        return free_space_loss_db(self.frequency_ghz) if self.reference_loss_db is None else self.reference_loss_db

    def path_loss_db(self, distance_m: float, shadowing_db: float = 0.0) -> float:
        return self.pl0_db + 10.0 * self.path_loss_exponent * math.log10(max(distance_m, D0_M) / D0_M) + shadowing_db

    def snr_db(self, distance_m: float, shadowing_db: float = 0.0) -> float:
        return self.tx_power_dbm - self.path_loss_db(distance_m, shadowing_db) - self.noise_floor_dbm

    def per_at_snr(self, snr_db: float, payload_bytes: int) -> float:
        """The packet error rate of a message of ``payload_bytes`` (the overhead is added here)."""
        return self.per_of_frame(snr_db, payload_bytes + self.overhead_bytes)

    def per_of_frame(self, snr_db: float, frame_bytes: int) -> float:
        """The packet error rate of a frame of ``frame_bytes``, headers and all."""
        if self.error_model == "table":
            return _interpolate(self.table, snr_db)
        bits = 8 * frame_bytes
        ber = bpsk_ber(snr_db)
        return 1.0 if ber >= 1.0 else -math.expm1(bits * math.log1p(-ber))

    def at(self, distance_m: float, payload_bytes: int, shadowing_db: float = 0.0) -> dict:
        """``path_loss_db``, ``snr_db`` and ``per`` of a message of ``payload_bytes`` at ``distance_m``."""
        snr = self.snr_db(distance_m, shadowing_db)
        return {"distance_m": distance_m, "frame_bytes": payload_bytes + self.overhead_bytes,
                "path_loss_db": self.path_loss_db(distance_m, shadowing_db), "snr_db": snr,
                "per": self.per_at_snr(snr, payload_bytes)}

    def to_doc(self) -> dict:
        doc = {"model": self.model, "frequency_ghz": self.frequency_ghz,
               **({"range_m": self.range_m} if self.range_m is not None else {"tx_power_dbm": self.tx_power_dbm}),
               "path_loss_exponent": self.path_loss_exponent, "noise_floor_dbm": self.noise_floor_dbm,
               "shadowing_db": self.shadowing_db, "shadowing_distance_m": self.shadowing_distance_m,
               "error_model": self.error_model, "overhead_bytes": self.overhead_bytes}
        if self.reference_loss_db is not None:
            doc["reference_loss_db"] = self.reference_loss_db
        if self.table:
            doc["table"] = [list(row) for row in self.table]
        return doc


def snr_for_per(radio: Radio, per: float, payload_bytes: int) -> float | None:
    """The SNR (dB) at which a message of ``payload_bytes`` has packet error rate ``per``: by
    bisection for BPSK (its PER falls with the SNR), the first crossing of a measured table;
    ``None`` where the curve never crosses it."""
    if radio.error_model == "table":
        rows = radio.table
        for (x0, y0), (x1, y1) in zip(rows, rows[1:]):
            if (y0 - per) * (y1 - per) <= 0 and y0 != y1:
                return x0 + (per - y0) * (x1 - x0) / (y1 - y0)
        return None
    lo, hi = -100.0, 100.0  # PER 1 and 0 for any frame
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if radio.per_at_snr(mid, payload_bytes) > per:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def power_for_range(radio: Radio, range_m: float) -> float | None:
    """The transmit power (dBm) at which a typical state's PER is 0.5 at ``range_m`` (the median
    link), or ``None`` where no SNR gives that PER."""
    snr = snr_for_per(radio, 0.5, typical_state_bytes())
    return None if snr is None else snr + radio.path_loss_db(range_m) + radio.noise_floor_dbm


def _interpolate(table, x: float) -> float:
    xs, ys = table[0][0], table[0][1]
    if x <= xs:
        return ys
    for (x0, y0), (x1, y1) in zip(table, table[1:]):
        if x <= x1:
            return y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return table[-1][1]


class Shadowing:
    """The seeded shadowing field of one run (:class:`Radio`'s docstring): ``db(a, b)`` for a
    link whose ends are at ``a`` and ``b`` -- symmetric, and 0 when ``shadowing_db`` is 0."""

    def __init__(self, radio: Radio, seed: int):
        self.sigma = radio.shadowing_db
        rng = np.random.default_rng([int(seed), zlib.crc32(b"radio-shadowing")])
        self._omega = rng.normal(0.0, 1.0 / radio.shadowing_distance_m, (SHADOWING_FEATURES, 2))
        self._phase = rng.uniform(0.0, 2.0 * math.pi, SHADOWING_FEATURES)
        self._scale = math.sqrt(2.0 / SHADOWING_FEATURES)

    def db(self, a, b) -> float:
        if self.sigma == 0.0:
            return 0.0
        mid = 0.5 * (np.asarray(a, float) + np.asarray(b, float))
        return float(self.sigma * self._scale * np.cos(self._omega @ mid + self._phase).sum())


def parse_radio(r, data: dict, where: str = "network.radio") -> Radio:
    """Validate ``[network.radio]`` with a scenario reader ``r`` (:class:`common.scenario_values._Reader`)."""

    r.keys(data, where, required=set(), optional={"model", *RANGES, "reference_loss_db", "error_model", "table",
                                                   "overhead_bytes", "range_m"})
    if "range_m" in data and "tx_power_dbm" in data:
        r.fail(f"{where}.range_m", "give tx_power_dbm or range_m (which sets the power), not both")
    r.choice(data, "model", where, MODELS)
    values = {k: (r.bounded(data, k, where, lo, hi, unit) if k in data else default)
              for k, (default, lo, hi, unit) in RANGES.items()}
    ref = None
    if "reference_loss_db" in data:
        ref = r.bounded(data, "reference_loss_db", where, *REFERENCE_LOSS_RANGE, "dB")
    error_model = r.choice(data, "error_model", where, ERROR_MODELS)
    table: tuple = ()
    if error_model == "table":
        if "table" not in data:
            r.fail(f"{where}.table", 'missing: error_model = "table" needs table = [[snr_db, per], ...]')
        table = _table(r, data["table"], f"{where}.table")
    elif "table" in data:
        r.fail(f"{where}.table", 'a table is read only with error_model = "table"')
    overhead = (r.integer(data, "overhead_bytes", where, *OVERHEAD_RANGE) if "overhead_bytes" in data
                else DEFAULT_OVERHEAD_BYTES)
    radio = Radio(reference_loss_db=ref, error_model=error_model, table=table, overhead_bytes=overhead, **values)
    if "range_m" not in data:
        return radio
    range_m = r.bounded(data, "range_m", where, *RANGE_M_RANGE, "m")
    power = power_for_range(radio, range_m)
    lo, hi = RANGES["tx_power_dbm"][1:3]
    if power is None:
        r.fail(f"{where}.range_m", "the table's PER never crosses 0.5: no distance is where a state's PER is 0.5")
    if not lo <= power <= hi:
        r.fail(f"{where}.range_m", f"{range_m:g} m needs a transmit power of {power:.4g} dBm, beyond [{lo:g}, {hi:g}] dBm")
    return Radio(reference_loss_db=ref, error_model=error_model, table=table, overhead_bytes=overhead,
                 **{**values, "tx_power_dbm": power}, range_m=range_m)


def _table(r, rows, key: str) -> tuple:
    ok = isinstance(rows, list) and 2 <= len(rows) <= MAX_TABLE_ROWS and all(
        isinstance(row, list) and len(row) == 2 and all(_is_finite_number(v) for v in row) for row in rows)
    if not ok:
        r.fail(key, f"expected 2 to {MAX_TABLE_ROWS} rows [snr_db, per] of finite numbers")
    out = tuple((float(s), float(p)) for s, p in rows)
    lo, hi = TABLE_SNR_RANGE
    for n, (s, p) in enumerate(out):
        if not lo <= s <= hi:
            r.fail(f"{key}[{n}]", f"expected an SNR within [{lo:g}, {hi:g}] dB, got {s:g}")
        if not 0.0 <= p <= 1.0:
            r.fail(f"{key}[{n}]", f"expected a packet error rate in [0, 1], got {p:g}")
        if n and not s > out[n - 1][0]:
            r.fail(f"{key}[{n}]", f"expected SNRs in increasing order, got {s:g} dB after {out[n - 1][0]:g} dB")
    return out




#: Sequence numbers per block of the radio's uniforms (one draw per message and link).
BLOCK = 4096


class RadioLinks:
    """The radio of one run (``radio`` with ``seed``) on every link between two agents.

    A message ``seq`` from ``src`` to ``dst`` of ``nbytes`` encoded bytes, sent while the two
    robots are at ``a`` and ``b``, is lost when its link's uniform for ``seq`` -- a stream of
    its own per run and directed link, apart from the other link faults' -- is below the PER of
    the link at that moment (:meth:`state`): the same messages are lost in every world, and the
    other faults decide as they would without a radio."""

    def __init__(self, radio: Radio, seed: int):
        self.radio, self.seed = radio, int(seed)
        self.shadowing = Shadowing(radio, seed)
        self._blocks: dict[tuple[str, str, int], np.ndarray] = {}

    @staticmethod
    def covers(src: str, dst: str) -> bool:
        """Whether ``src -> dst`` is a radio link: between two agents (a robot's own sensor, the
        field service, and the observers are not)."""
        return src != dst and roster.is_agent(src) and roster.is_agent(dst)

    def _link(self, a, b) -> tuple[float, float]:
        """``(distance m, SNR dB)`` of the link between robots at ``a`` and ``b``."""
        d = math.hypot(a[0] - b[0], a[1] - b[1])
        return d, self.radio.snr_db(d, self.shadowing.db(a, b))

    def state(self, a, b, nbytes: int) -> tuple[float, float, float]:
        """``(distance m, SNR dB, PER)`` of a message of ``nbytes`` between robots at ``a`` and ``b``."""
        d, snr = self._link(a, b)
        return d, snr, self.radio.per_at_snr(snr, nbytes)

    def uniform(self, src: str, dst: str, seq: int) -> float:
        """Link ``src -> dst``'s uniform for message (or packet) ``seq``: a message is lost when
        it is below the link's PER."""
        b, i = divmod(seq, BLOCK)
        block = self._blocks.get((src, dst, b))
        if block is None:
            key = [self.seed, zlib.crc32(b"radio"), zlib.crc32(src.encode()), zlib.crc32(dst.encode()), b]
            block = self._blocks[(src, dst, b)] = np.random.default_rng(key).random(BLOCK)
            self._blocks.pop((src, dst, b - 2), None)  # a long run's memory stays flat (a block is its key's)
        return float(block[i])

    def lost(self, src: str, dst: str, seq: int, a, b, nbytes: int) -> bool:
        """Whether message ``seq`` of ``nbytes`` from ``src`` at ``a`` to ``dst`` at ``b`` is lost."""
        return self.uniform(src, dst, seq) < self.state(a, b, nbytes)[2]

    def packet_per(self, a, b, packet_bytes: int) -> float:
        """The PER of an IP packet of ``packet_bytes`` between robots at ``a`` and ``b`` (the
        packet plane: its frame is the packet and :data:`LINK_LAYER_BYTES`)."""
        return self.radio.per_of_frame(self._link(a, b)[1], packet_bytes + LINK_LAYER_BYTES)
