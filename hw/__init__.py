"""JammingSnake hardware layer: command vocabulary, wire protocol, host driver,
board emulator and execution journal.

Importable without the planner (standard library + pyserial only):

* :mod:`hw.commands` -- commands in mm/deg/s, JSON I/O, the board's interlocks;
* :mod:`hw.protocol` -- COBS framing, CRC-16/CCITT-FALSE, messages (``docs/protocol.md``);
* :mod:`hw.driver`   -- host side on pyserial: identify, home, stream, resume, safe state;
* :mod:`hw.emulator` -- the board on a pseudo-terminal, with fault injection;
* :mod:`hw.journal`  -- append-only fsync'd JSONL execution log;
* :mod:`hw.errors`   -- the small exception hierarchy (``exit_code`` 2 = bad input/port).
"""
