"""``hilservo identify``: identify the machine on the bus (or a scenario in-process), design the laws from
it, verify them on the circle beside the hand-derived ones (``hilservo.ident``)."""

from __future__ import annotations

import json
from pathlib import Path

from hilservo.shared.options import (
    CLOCK_HELP,
    UsageError,
    add_bus_arguments,
    add_clock_argument,
    add_profile_arguments,
    bus_spec,
    clock_of,
    profile_of,
)
from hilservo.shared.pacing import Pacing

ROWS = (("inertia", "J", "V/(m/s^2)", 1.0), ("damping", "B", "V/(m/s)", 1.0), ("coulomb", "Coulomb", "V", 1.0),
        ("stiction", "breakaway", "V", 1.0), ("strengthening", "strengthening", "V", 1.0),
        ("strengthening_speed", "  at speed", "mm/s", 1e3), ("table_fraction", "table share of J", "", 1.0),
        ("resonance_hz", "resonance", "Hz", 1.0), ("resonance_damping", "  damping", "", 1.0),
        ("amplifier_lag_s", "amplifier lag", "ms", 1e3))


def _program(args):
    from hilservo.ident.program import Program

    checks = ((args.amplitude, 0.01, 1.0, "--amplitude"), (args.travel_mm, 5.0, 500.0, "--travel-mm"),
              (args.max_volts, 0.5, 10.0, "--max-volts"), (args.gain_inertia, 1e-3, 100.0, "--gain-inertia"))
    for value, lo, hi, name in checks:
        if not lo <= value <= hi:
            raise UsageError(f"{name} {value:g}: must be in [{lo:g}, {hi:g}]")
    try:
        program = Program(amplitude=args.amplitude, travel_m=args.travel_mm * 1e-3, max_volts=args.max_volts,
                          gain_inertia=args.gain_inertia)
        program.build()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return program


def format_result(r: dict) -> str:
    lines = [f"identified ({r['mode']}, {r['profile']}): {r['cycles']} cycles, {r['seconds']:.1f} s of schedule, "
             f"run {r['run_wall_s']:.1f} s wall, analysis {r['analysis_s']:.1f} s; "
             f"travel +-{r['travel_used_mm']:.1f} mm; "
             f"command delay {r['command_delay_s'] * 1e6:.0f} us",
             f"{'':<18}{'x':>22}{'y':>22}   (95 % intervals)"]
    for key, label, unit, scale in ROWS:
        cells = []
        for axis in ("x", "y"):
            e = r["axes"][axis][key]
            cells.append("none" if e.get("none") else f"{e['value'] * scale:.4g} +- {e['uncertainty'] * scale:.2g}")
        lines.append(f"{label + (' ' + unit if unit else ''):<18}{cells[0]:>22}{cells[1]:>22}")
    return "\n".join(lines)


def format_verify(rows: dict) -> str:
    lines = ["verify, the paper's circle: e_M x/y um, hand-derived model -> identified model (ratio)"]
    for law, row in rows.items():
        h, i, q = row["hand_e_max_um"], row["identified_e_max_um"], row["ratio"]
        t = row.get("true_model_e_max_um")
        lines.append(f"  {law:<4} {h[0]:6.2f}/{h[1]:<6.2f} -> {i[0]:6.2f}/{i[1]:<6.2f} ({q[0]:.2f}x/{q[1]:.2f}x)"
                     + (f"; the machine's own values: {t[0]:.2f}/{t[1]:.2f}" if t else "")
                     + ("" if all(row["stable"]) else "  NOT STABLE"))
    return "\n".join(lines)


def cmd_identify(args) -> int:
    from firmware_sim.scenario import load_scenario, resolve_scenario
    from hilservo.ident.design import describe
    from hilservo.ident.session import designed as designed_law
    from hilservo.ident.session import identify_bus, identify_direct, verify_bus, verify_direct
    from hilservo.rig.runs import default_out_dir

    program = _program(args)
    profile = profile_of(args)
    if not 0.1 <= args.start_timeout_s <= 600:
        raise UsageError(f"--start-timeout-s {args.start_timeout_s:g}: must be in [0.1, 600]")
    if args.command_delay_us is not None and not 0 <= args.command_delay_us <= 100_000:
        raise UsageError(f"--command-delay-us {args.command_delay_us:g}: must be in [0, 100000]")
    stamp = default_out_dir()
    out = Path(args.out) if args.out else stamp.with_name("identify-" + stamp.name)
    delay = None if args.command_delay_us is None else args.command_delay_us * 1e-6
    if args.direct:
        scenario = load_scenario(resolve_scenario(args.direct, Path.cwd()))
        print(f"hilservo identify: in-process against scenario {scenario.name}; results in {out}/", flush=True)
        r = identify_direct(scenario, program, out, profile)
    else:
        spec = bus_spec(args)
        print(f"hilservo identify: bus {spec.describe()}, {args.clock}; results in {out}/", flush=True)
        r = identify_bus(spec, program, clock_of(args), out, profile, delay_s=delay,
                         shared_bus=args.shared_bus, start_timeout_s=args.start_timeout_s)
    print(format_result(r))
    designed = {law: describe(designed_law(r, law)) for law in ("pd", "dob", "arc")}  # as --verify runs them
    (out / "designed.json").write_text(json.dumps(designed, indent=1) + "\n")
    print(f"designed from it: PD wn {designed['pd']['wn_rad_s']:g} rad/s, "
          f"DOB tau {designed['dob']['tau_s'] * 1e3:.2f} ms, "
          f"ARC K {designed['arc']['arc_k'][0]:.0f}/{designed['arc']['arc_k'][1]:.0f}, d bounds "
          f"+-{designed['arc']['d_bounds_v'][1]:g} V")
    if args.verify:
        rows = (verify_direct(r, scenario) if args.direct else
                verify_bus(r, spec, clock_of(args), out / "verify", profile))
        (out / "verify.json").write_text(json.dumps(rows, indent=1) + "\n")
        print(format_verify(rows))
    print(f"wrote {out}/identified.toml, identification.json, designed.json"
          + (", bode.png" if (out / "bode.png").exists() else "") + (", verify.json" if args.verify else ""))
    return 0


def register(sub) -> None:
    p = sub.add_parser("identify", help="identify the machine over the bus: J, B, friction, breakaway, resonance, "
                                        "amplifier lag, each with its interval; design the laws from it")
    add_bus_arguments(p)
    add_profile_arguments(p)
    add_clock_argument(p, Pacing.REALTIME.value, help="as hilservo run (default realtime). " + CLOCK_HELP)
    p.add_argument("--out", help="results folder (default runs/identify-<timestamp>)")
    p.add_argument("--direct", metavar="SCENARIO",
                   help="no bus: identify this scenario (a built-in name or a .toml) in-process")
    g = p.add_argument_group("the safe envelope")
    g.add_argument("--amplitude", type=float, default=1.0,
                   help="scale of the multisine, (0, 1] (default 1); lower, the intervals widen (lines lost in "
                        "the encoder's quantisation are left out)")
    g.add_argument("--travel-mm", type=float, default=40.0,
                   help="each axis stays within this of where it starts (default 40; the schedule needs 33)")
    g.add_argument("--max-volts", type=float, default=6.0, help="the largest command it sends (default 6 V)")
    g.add_argument("--gain-inertia", type=float, default=0.6,
                   help="a guess of J (V per m/s^2) for the holding loop's gains; half to twice the truth works "
                        "(default 0.6)")
    p.add_argument("--command-delay-us", type=float, default=None,
                   help="when a command acts after its SYNC (default: lockstep 100, else the median of this "
                        "controller's SYNC-to-send times; a drive that applies at the next SYNC: the period)")
    p.add_argument("--verify", action="store_true",
                   help="then run the paper's circle with PD, DOB and ARC designed from the identified machine "
                        "and from the hand-derived one, side by side")
    p.add_argument("--start-timeout-s", type=float, default=10.0, help="as hilservo run")
    p.set_defaults(func=cmd_identify)
