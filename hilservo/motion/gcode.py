"""The X-Y subset of G-code a 3-axis mill's contour uses, read into lines and arcs (then ``profile``).

Words: G0 (rapid, at ``FeedLimits.rapid_m_s``), G1 (feed), G2 / G3 (clockwise / counter-clockwise arcs,
centre by I and J, incremental from the start, or by R: R > 0 the short arc, R < 0 the long one), G4 P
(dwell, seconds), G17 (the XY plane: the only one), G20 / G21 (inch / mm), G90 / G91 (absolute /
incremental X and Y), G94 (feed per minute: the only mode), F (feed, per minute), N (line numbers), M2 /
M30 (end); ``( ... )`` and ``;`` comments. Spindle, coolant and tool words (S, T, M3-M9) do not move X or Y
and are passed over. Anything else is one error line naming the file, the line and the word, and so is an
arc whose end point is not on its circle.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from hilservo.motion.feed import FeedLimits, Segment, sample
from hilservo.motion.trajectory import Trajectory
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.schema import ConfigError

WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
PASSED_OVER = {"S", "T"}
PASSED_OVER_M = {3, 4, 5, 6, 7, 8, 9}
ARC_TOLERANCE_M = 2e-6  # LinuxCNC's 0.002 mm
ARC_TOLERANCE_SHARE = 1e-3  # ... or 0.1 % of the radius, the larger


def _strip(line: str) -> str:
    line = re.sub(r"\([^)]*\)", " ", line)
    return line.split(";", 1)[0].strip()


def parse(text: str, source: str, limits: FeedLimits) -> list[Segment]:
    """The program's moves as segments, in metres, from the start point (0, 0)."""
    scale, absolute = 1e-3, True
    feed = None
    pos = (0.0, 0.0)
    segments: list[Segment] = []
    motion = None
    for line_no, raw in enumerate(text.splitlines(), 1):
        line = _strip(raw)
        if not line or line == "%":
            continue
        rest = WORD.sub(" ", line).strip()
        if rest:
            raise ConfigError(f"{source}: line {line_no}: cannot read {rest.split()[0]!r}")
        words: dict[str, float] = {}
        codes: list[tuple[str, float]] = []
        for letter, value in WORD.findall(line):
            letter = letter.upper()
            number = float(value)
            if letter in ("G", "M"):
                codes.append((letter, number))
            elif letter == "N" or letter in PASSED_OVER:
                continue
            elif letter in "XYIJRFP":
                if letter in words:
                    raise ConfigError(f"{source}: line {line_no}: {letter} given twice")
                words[letter] = number
            else:
                hint = " (the rig has X and Y only)" if letter in "ZABCUVW" else ""
                raise ConfigError(f"{source}: line {line_no}: unsupported word {letter}{value}{hint}")
        dwell = False
        for letter, number in codes:
            code = int(number) if number == int(number) else None
            word = f"{letter}{value_text(number)}"
            if letter == "M":
                if code in (2, 30):
                    return segments
                if code in PASSED_OVER_M:
                    continue
                raise ConfigError(f"{source}: line {line_no}: unsupported word {word}")
            if code in (0, 1, 2, 3):
                motion = code
            elif code == 4:
                dwell = True
            elif code == 17 or code == 94:
                pass
            elif code == 20:
                scale = 0.0254
            elif code == 21:
                scale = 1e-3
            elif code == 90:
                absolute = True
            elif code == 91:
                absolute = False
            else:
                raise ConfigError(f"{source}: line {line_no}: unsupported word {word}")
        if "F" in words:
            if words["F"] <= 0:
                raise ConfigError(f"{source}: line {line_no}: F{value_text(words['F'])}: a feed must be positive")
            feed = words["F"] * scale / 60.0
        if dwell:
            if "P" not in words or words["P"] < 0:
                raise ConfigError(f"{source}: line {line_no}: G4 needs P, the dwell in seconds (>= 0)")
            segments.append(Segment(pos, pos, 0.0, dwell_s=words["P"], line_no=line_no))
            continue
        if "X" not in words and "Y" not in words:
            if motion in (2, 3) and ("I" in words or "J" in words):  # a full circle back to the start
                pass
            else:
                continue
        if motion is None:
            raise ConfigError(f"{source}: line {line_no}: a move before any G0/G1/G2/G3")
        x = words.get("X", pos[0] / scale if absolute else 0.0) * scale
        y = words.get("Y", pos[1] / scale if absolute else 0.0) * scale
        end = (x, y) if absolute else (pos[0] + x, pos[1] + y)
        if motion == 0:
            segments.append(Segment(pos, end, limits.rapid_m_s, line_no=line_no))
        else:
            if feed is None:
                raise ConfigError(f"{source}: line {line_no}: G{motion} with no feed (F) given yet")
            if motion == 1:
                segments.append(Segment(pos, end, feed, line_no=line_no))
            else:
                segments.append(_arc(pos, end, words, scale, motion == 2, feed, source, line_no))
        pos = end
    return segments


def value_text(number: float) -> str:
    return str(int(number)) if number == int(number) else f"{number:g}"


def _arc(start, end, words, scale, clockwise, feed, source, line_no) -> Segment:
    if "R" in words:
        if "I" in words or "J" in words:
            raise ConfigError(f"{source}: line {line_no}: an arc takes I/J or R, not both")
        r = words["R"] * scale
        chord = math.dist(start, end)
        if chord == 0.0:
            raise ConfigError(f"{source}: line {line_no}: R{value_text(words['R'])}: an R arc cannot end where "
                              "it starts (use I/J for a full circle)")
        if chord > 2 * abs(r) + ARC_TOLERANCE_M:
            raise ConfigError(f"{source}: line {line_no}: R{value_text(words['R'])}: the end point is not on "
                              f"the circle (the chord is {chord * 1e3:.4g} mm, the diameter {2 * abs(r) * 1e3:.4g} mm)")
        h = math.sqrt(max(r * r - chord * chord / 4, 0.0))
        mx, my = (start[0] + end[0]) / 2, (start[1] + end[1]) / 2
        lx, ly = -(end[1] - start[1]) / chord, (end[0] - start[0]) / chord  # left of the chord
        side = (-1.0 if clockwise else 1.0) * (1.0 if r > 0 else -1.0)
        center = (mx + side * h * lx, my + side * h * ly)
    else:
        center = (start[0] + words.get("I", 0.0) * scale, start[1] + words.get("J", 0.0) * scale)
    r0, r1 = math.dist(center, start), math.dist(center, end)
    if r0 == 0.0:
        raise ConfigError(f"{source}: line {line_no}: the arc's centre is its start point")
    if abs(r1 - r0) > max(ARC_TOLERANCE_M, ARC_TOLERANCE_SHARE * r0):
        word = "R" if "R" in words else ("J" if "J" in words and "I" not in words else "I")
        raise ConfigError(f"{source}: line {line_no}: {word}: the end point is not on the arc's circle (radius "
                          f"{r0 * 1e3:.4g} mm at the start, {r1 * 1e3:.4g} mm at the end)")
    a0 = math.atan2(start[1] - center[1], start[0] - center[0])
    a1 = math.atan2(end[1] - center[1], end[0] - center[0])
    sweep = a1 - a0
    if clockwise:
        sweep = -((-sweep) % (2 * math.pi)) or -2 * math.pi
    else:
        sweep = (sweep % (2 * math.pi)) or 2 * math.pi
    return Segment(start, end, feed, center, r0, sweep, line_no=line_no)


def load_gcode(path: Path | str, period_s: float = PERIOD_S, limits: FeedLimits | None = None,
               dwell_s: float = 0.1) -> Trajectory:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    limits = limits or FeedLimits()
    segments = parse(text, str(path), limits)
    if not any(s.length > 0 for s in segments):
        raise ConfigError(f"{path}: no X/Y motion in the program")
    return sample(segments, period_s, limits, dwell_s, f"G-code {path.name}")
