"""Which column of a record is time, input, output (or set-point): by option, by name, by position.

Used by every loader (CSV, .mat, TDMS). A column is chosen, in this order:

1. by the option the user gave (``--time``/``--input``/``--output``): the exact name, the name
   without regard to case, the last part of a ``group/channel`` or ``struct.field`` path, or a
   0-based index;
2. by its name, compared with the synonyms of each role in English, German, Spanish, French and
   Vietnamese, and the common lab names (TCLab's ``Q1``/``T1``, ``PWM``, ``duty``, ``heater``,
   ``temp``), accents, case, units in brackets and punctuation ignored: ``Zeit [s]``,
   ``Geschwindigkeit (U/min)``, ``thời gian``, ``tốc độ``;
3. by position, among the columns left — and then a note says so, naming the columns chosen and
   the options that choose others, because a guess the user does not see is a wrong model
   waiting to happen.

Index-like columns (an empty header, ``index``/``Unnamed: 0``, or the values 0, 1, 2, … / 1, 2,
3, …) are never taken by position as a signal: pandas' ``to_csv`` and many loggers write one. A
name the roles would match but that several columns share (``y,y,y``) is refused, since which
one is meant cannot be known.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Callable, Sequence

import numpy as np

from servotune.kernel.errors import InputError

# Header names (normalised: see ``normalise``) for each role.
NAMES = {
    "time": ("t", "time", "times", "timestamp", "sec", "secs", "second", "seconds", "t s", "time s",
             # de, es, fr, vi
             "zeit", "zeitstempel", "sekunden", "tiempo", "segundos", "temps", "secondes", "thoi gian"),
    "input": ("u", "input", "voltage", "volt", "volts", "drive", "command", "cmd", "motor", "motor voltage",
              "input voltage", "control", "control signal", "in", "vin", "u v", "u in", "actuator", "ao",
              "motorspannung", "spannung", "eingang", "eingangsspannung", "stellgrosse", "stellgroesse",
              "ankerspannung", "voltaje", "tension", "entrada", "voltaje motor", "tension motor",
              "senal de control", "tension moteur", "commande", "entree", "dien ap", "dien ap dong co",
              "dien ap vao", "dau vao",
              # duty-cycle and heater inputs (TCLab's Q1, an ESP32's PWM)
              "q1", "q", "heater", "heater power", "heater 1", "pwm", "duty", "duty cycle", "power", "op"),
    "output": ("y", "output", "speed", "velocity", "rpm", "tacho", "tachometer", "tacho voltage", "omega",
               "measured", "measured speed", "motor speed", "out", "vout", "y v", "y out", "ai", "n",
               "geschwindigkeit", "drehzahl", "ausgang", "istwert", "velocidad", "salida", "velocidad motor",
               "vitesse", "sortie", "vitesse moteur", "toc do", "toc do dong co", "dau ra",
               # temperatures (TCLab's T1) and encoder speeds
               "t1", "temp", "temperature", "temperatur", "temp 1", "heater temp", "pv", "encoder", "enc",
               "encoder speed", "w"),
    "setpoint": ("r", "setpoint", "set point", "reference", "ref", "r rpm", "target", "demand",
                 "sollwert", "fuhrungsgrosse", "fuehrungsgroesse", "referencia", "consigna", "consigne",
                 "reference vitesse", "dat", "gia tri dat", "tham chieu"),
}
_UNIT_TOKENS = {"s", "sec", "ms", "v", "volt", "volts", "rpm", "rad s", "rad", "a", "u min", "1 min", "degc", "deg",
                "c", "pct", "percent"}
_INDEX_NAMES = {"", "index", "idx", "unnamed 0", "nr", "no", "sample", "samples", "k", "n sample", "#"}
# Letters NFKD does not split into a base and a combining mark.
_FOLD = str.maketrans({"đ": "d", "Đ": "D", "ß": "ss", "ø": "o", "Ø": "O", "æ": "ae", "œ": "oe"})


def normalise(name: str) -> str:
    """Lower case, accents folded (``ü`` → ``u``, ``đ`` → ``d``), units and punctuation dropped."""
    text = unicodedata.normalize("NFKD", str(name).translate(_FOLD))
    text = "".join(c for c in text if not unicodedata.combining(c)).lower()
    text = re.sub(r"\(.*?\)|\[.*?\]|\{.*?\}", " ", text)
    text = re.sub(r"[^a-z0-9]+", " ", text).strip()
    tokens = text.split()
    while len(tokens) > 1 and tokens[-1] in _UNIT_TOKENS:
        tokens.pop()
    return " ".join(tokens)


def _last_part(name: str) -> str:
    return re.split(r"[/.]", name)[-1]


def is_index_like(name: str | None, values: np.ndarray | None) -> bool:
    """An index column: an empty or index-like header, or the values 0, 1, 2, … (or 1, 2, 3, …)."""
    if name is not None and normalise(name) in _INDEX_NAMES:
        return True
    if values is None or values.size < 3 or not np.all(np.isfinite(values)):
        return False
    return bool(values[0] in (0.0, 1.0) and np.all(np.diff(values) == 1.0))


def resolve_columns(source: str, names: Sequence[str] | None, n_cols: int, given: dict,
                    values: Callable[[int], np.ndarray | None] | None = None,
                    labels: Sequence[str] | None = None,
                    detect_names: Sequence[str] | None = None) -> tuple[dict, list]:
    """Choose one column per role; returns ``({role: index}, notes)``.

    Parameters
    ----------
    source : str
        The file, for messages.
    names : sequence of str or None
        The column names (a CSV header, variable paths, ``group/channel``), None without a header.
    n_cols : int
        Number of columns.
    given : dict
        Role → the user's choice (name or 0-based index as text) or None; its keys, in order,
        are the roles to fill (``time``, ``input``, ``output``, ``setpoint``).
    values : callable, optional
        ``values(i)`` the numeric column i (or None), to recognise index columns.
    labels : sequence of str, optional
        How to name each column in messages (default ``names``).
    detect_names : sequence of str, optional
        The names compared with the synonyms (default ``names``; a .mat structure gives
        ``speed`` for ``speed.signals.values``).

    Raises
    ------
    InputError
        Unknown or out-of-range choice, a role's name shared by several columns, one column for
        two roles, or too few columns.
    """
    roles = list(given)
    shown = list(labels) if labels is not None else (list(names) if names else [str(i) for i in range(n_cols)])
    chosen: dict[str, int] = {}
    for role in roles:
        if given[role] is not None:
            chosen[role] = _find_column(source, names, n_cols, str(given[role]), role)
    if names:
        normal = [normalise(h) for h in (detect_names if detect_names is not None else names)]
        for role in roles:
            if role in chosen:
                continue
            hits = [i for i, name in enumerate(normal) if name in NAMES[role] and i not in chosen.values()]
            if role == "time" and values is not None and len(hits) > 1:
                # Two time names (``Zeit,t,u,y``): one that only counts samples is an index, not the time.
                real = [i for i in hits if not is_index_like(None, values(i))]
                hits = real or hits
            if not hits:
                continue
            same = [i for i in hits if normal[i] == normal[hits[0]]]
            if len(same) > 1:
                raise InputError(
                    f"{source}: {len(same)} columns are named {shown[same[0]]!r} (columns "
                    f"{', '.join(str(i) for i in same)}): which is the {role} cannot be known; choose with "
                    f"--{_option(role)} and a 0-based index")
            chosen[role] = hits[0]
    guessed = [role for role in roles if role not in chosen]
    notes = []
    if guessed:
        free = [i for i in range(n_cols) if i not in chosen.values()]
        index_like = {i for i in free
                      if is_index_like(names[i] if names else None, values(i) if values else None)}
        signals = [i for i in free if i not in index_like]
        for role in guessed:
            # An index column may stand in for time (it counts samples) but never for a signal.
            pool = signals if (role != "time" or signals and len(signals) >= len(guessed)) else free
            pool = [i for i in pool if i not in chosen.values()]
            if not pool:
                skipped = f" (index-like columns {sorted(index_like)} are not signals)" if index_like else ""
                raise InputError(f"{source}: no column left for the {role}{skipped}; "
                                 f"choose it with --{_option(role)}")
            chosen[role] = pool[0]
        why = "the header names are not recognised" if names else "the file has no header"
        picks = ", ".join(f"{role} = column {chosen[role]} ({shown[chosen[role]]!r})" for role in guessed)
        skipped = f"; index-like column{'s' if len(index_like) > 1 else ''} " \
                  f"{', '.join(str(i) for i in sorted(index_like))} skipped" if index_like else ""
        notes.append(f"columns taken by position because {why}: {picks}{skipped}; choose others with "
                     + "/".join(f"--{_option(r)}" for r in guessed))
    used = [chosen[r] for r in roles]
    if len(set(used)) < len(used):
        dup = [r for r in roles if used.count(chosen[r]) > 1]
        raise InputError(f"{source}: the same column is used for {' and '.join(dup)}")
    return {role: chosen[role] for role in roles}, notes


def _option(role: str) -> str:
    return {"setpoint": "setpoint"}.get(role, role)


def _find_column(source: str, names: Sequence[str] | None, n_cols: int, spec: str, role: str) -> int:
    """The column the user named: exact name, any case, last path part, else 0-based index."""
    if names:
        for match in (lambda n: n == spec,
                      lambda n: n.strip().lower() == spec.strip().lower(),
                      lambda n: _last_part(n).strip().lower() == spec.strip().lower()):
            hits = [i for i, name in enumerate(names) if match(name)]
            if len(hits) == 1:
                return hits[0]
            if len(hits) > 1:
                raise InputError(f"{source}: --{_option(role)} {spec!r} matches {len(hits)} columns "
                                 f"({', '.join(str(i) for i in hits)}); give a 0-based index or the full name")
    if re.fullmatch(r"\d+", spec.strip()):
        idx = int(spec)
        if idx < n_cols:
            return idx
        raise InputError(f"{source}: --{_option(role)} {spec}: column index out of range "
                         f"(the file has {n_cols} columns, 0-based)")
    listed = ", ".join(repr(h) for h in names) if names else "none (the file has no header)"
    raise InputError(f"{source}: --{_option(role)} {spec!r}: no such column; columns are {listed}")
