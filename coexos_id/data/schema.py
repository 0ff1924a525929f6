"""The dataset schema as typed, frozen metadata: participants, trials, their streams, the manifest.

``datasets/README.md`` is the authoritative description of the fields; :mod:`coexos_id.data.manifest`
reads and checks ``manifest.json`` into these classes and writes them back.
"""

from __future__ import annotations

import dataclasses
import types

MANIFEST = "manifest.json"
FORMAT = "coexos-id/dataset"
FORMAT_VERSION = 1
PAPER_EXPERIMENTS = ("I", "II", "III", "IV")      # protocol.EXPERIMENTS: the paper's
DESIGNED = "designed"                              # session_plan.EXPERIMENT: a session file's trial (design)
EXPERIMENTS = (*PAPER_EXPERIMENTS, DESIGNED)       # (spelled here so that reading a manifest imports no JAX;
                                                   # tests/test_session_plan.py checks they agree)

PARTICIPANT_REQUIRED = ("id", "side", "sex", "height_m", "weight_kg", "l0_m")
# Optional measured set-up of a participant: flat parameter name of each.
PARTICIPANT_OPTIONAL = {
    "upper_arm_length_m": "arm.upper_arm_length_m",
    "forearm_length_m": "arm.forearm_length_m",
    "hand_length_m": "arm.hand_length_m",
    "d0_m": "geometry.d0_m",
    "upper_arm_strap_m": "geometry.upper_arm_strap_m",
    "forearm_strap_m": "geometry.forearm_strap_m",
}
TRIAL_REQUIRED = ("id", "participant", "experiment", "plane_deg", "elbow_deg", "locked", "strapped",
                  "sample_rate_hz", "file")
# Optional: protocol timing (``protocol.TrialSpec`` fields), acquisition streams, free text.
PROTOCOL_FIELDS = ("phi_start_deg", "phi_peak_deg", "speed_deg_s", "hold_s", "settle_s")
TRIAL_OPTIONAL = ("protocol", "streams", "notes")
STREAM_FIELDS = ("columns", "delay_s", "method", "reliable")


@dataclasses.dataclass(frozen=True)
class ParticipantInfo:
    id: str
    side: str
    sex: str
    height_m: float
    weight_kg: float
    l0_m: float
    upper_arm_length_m: float | None = None
    forearm_length_m: float | None = None
    hand_length_m: float | None = None
    d0_m: float | None = None
    upper_arm_strap_m: float | None = None
    forearm_strap_m: float | None = None

    def measured(self) -> dict[str, float]:
        """Measured quantities as ``{flat parameter name: value}`` (l0 and the optional set-up)."""
        out = {"shoulder.l0_m": self.l0_m}
        for field, flat in PARTICIPANT_OPTIONAL.items():
            v = getattr(self, field)
            if v is not None:
                out[flat] = v
        return out

    def base_params(self):
        """Parameters of this participant before any fit: defaults scaled to the anthropometrics,
        with the measured l0, segment lengths and set-up written in."""
        from coexos_id.model import params
        base = params.default_params(self.height_m, self.weight_kg, self.sex, self.l0_m)
        flat = self.measured()
        if self.forearm_length_m is not None and self.forearm_strap_m is None:
            # default strap position follows the forearm length (params.default_params)
            flat["geometry.forearm_strap_m"] = 0.6 * self.forearm_length_m
        return params.from_flat(flat, base, f"participant {self.id}")


@dataclasses.dataclass(frozen=True)
class StreamInfo:
    """One acquisition path of a trial: its columns and the delay the importer estimated.

    ``delay_s``: the delay still present in the file (a sample stamped ``t`` holds
    the value at ``t - delay_s``), ``None`` if unknown; importers write only
    reliable estimates here (``data.align``), indicative ones go to the
    trial file's ``time_alignment`` metadata.
    """
    columns: tuple[str, ...]
    delay_s: float | None = None
    method: str = ""
    reliable: bool = False

    def to_json(self) -> dict:
        d = {"columns": list(self.columns)}
        if self.delay_s is not None:
            d.update(delay_s=self.delay_s, method=self.method, reliable=self.reliable)
        return d


@dataclasses.dataclass(frozen=True)
class TrialInfo:
    id: str
    participant: str
    experiment: str
    plane_deg: float
    elbow_deg: float
    locked: tuple[str, ...]
    strapped: tuple[str, ...]
    sample_rate_hz: float
    file: str
    protocol: types.MappingProxyType = dataclasses.field(default_factory=lambda: types.MappingProxyType({}))
    streams: types.MappingProxyType = dataclasses.field(default_factory=lambda: types.MappingProxyType({}))
    notes: str = ""

    def delay_of(self, column: str) -> float:
        """Reliable delay [s] of the stream holding ``column`` (0 if none was estimated or reliable)."""
        for st in self.streams.values():
            if column in st.columns and st.reliable and st.delay_s is not None:
                return st.delay_s
        return 0.0

    def spec(self):
        """The trial as a ``protocol.TrialSpec`` (condition and, for simulated trials, the timing); a
        designed trial as a ``session_plan.SessionTrial`` of its condition at its start pose (its moves
        are in the trial file's ``protocol`` metadata, not in the manifest)."""
        if self.experiment == DESIGNED:
            from coexos_id.experiments import session_plan
            return session_plan.SessionTrial(self.id, self.locked, self.strapped,
                                             session_plan.Pose(plane_deg=self.plane_deg, elbow_deg=self.elbow_deg))
        from coexos_id.experiments import protocol
        return protocol.TrialSpec(experiment=self.experiment, plane_deg=self.plane_deg, elbow_deg=self.elbow_deg,
                                  locked=self.locked, strapped=self.strapped, **dict(self.protocol))

    def condition(self):
        return self.spec().condition()


@dataclasses.dataclass(frozen=True)
class Manifest:
    participants: tuple[ParticipantInfo, ...]
    trials: tuple[TrialInfo, ...]
    name: str = ""
    description: str = ""

    def participant(self, pid: str) -> ParticipantInfo:
        for p in self.participants:
            if p.id == pid:
                return p
        raise KeyError(f"no participant {pid!r}; the manifest has {[p.id for p in self.participants]}")

    def trial(self, tid: str) -> TrialInfo:
        for t in self.trials:
            if t.id == tid:
                return t
        raise KeyError(f"no trial {tid!r}; the manifest has {[t.id for t in self.trials]}")

    def trials_of(self, pid: str) -> tuple[TrialInfo, ...]:
        return tuple(t for t in self.trials if t.participant == pid)

    def to_json(self) -> dict:
        def clean(obj):
            d = {}
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                if f.name == "streams":
                    v = {k: st.to_json() for k, st in v.items()}
                elif isinstance(v, types.MappingProxyType):
                    v = dict(v)
                if isinstance(v, tuple):
                    v = list(v)
                if v is None or (f.name in TRIAL_OPTIONAL and not v):
                    continue
                d[f.name] = v
            return d
        return {"format": FORMAT, "version": FORMAT_VERSION, "name": self.name, "description": self.description,
                "participants": [clean(p) for p in self.participants], "trials": [clean(t) for t in self.trials]}
