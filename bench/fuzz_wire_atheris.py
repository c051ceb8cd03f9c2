"""Coverage-guided fuzzing of the wire decoders with atheris (by hand, not in CI).

    pip install atheris
    python bench/fuzz_wire_atheris.py -atheris_runs=2000000        # or -max_total_time=60

Each input goes to StateValidator.decode and decode_command. A crash is any exception escaping them, or a
call that returns None without counting exactly one rejection, or accepts a non-finite / out-of-range value.
"""

from __future__ import annotations

import math
import sys


def main() -> None:
    import atheris

    with atheris.instrument_imports():
        from agent import wire

    def finite3(v, lim) -> bool:
        return len(v) == 3 and all(math.isfinite(x) and abs(x) <= lim for x in v)

    def one(data: bytes) -> None:
        v = wire.StateValidator()
        s = v.decode(4, data)
        if s is None:
            assert v.rejected.total == 1
        else:
            assert v.rejected.total == 0 and s.id == 4 and s.seq >= 0 and math.isfinite(s.t)
            assert finite3(s.p, wire.P_MAX_M) and finite3(s.vel, wire.V_MAX_MPS)
        rej = wire.Rejections()
        c = wire.decode_command(data, rej)
        if c is None:
            assert rej.total == 1
        else:
            assert rej.total == 0 and c.cmd in wire.COMMANDS and math.isfinite(c.t)

    atheris.Setup(sys.argv, one)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
