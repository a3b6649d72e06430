"""Progress that a person reads: a tqdm bar on a terminal, plain timestamped lines elsewhere (a log file,
CI, a pipe), where tqdm's carriage returns would pile up into one unreadable line."""

from __future__ import annotations

import sys
import time


class PlainProgress:
    """tqdm's small interface (update, set_description, set_postfix, close), printing one line per
    ``every`` seconds and one at the end."""

    def __init__(self, total=None, initial: int = 0, desc: str = "", unit: str = "it", disable: bool = False,
                 every: float = 30.0, file=None, **_):
        self.total, self.n, self.desc, self.unit, self.disable = total, initial, desc, unit, disable
        self.every, self.file, self.postfix = every, file or sys.stderr, {}
        self.t0 = self.t_last = time.monotonic()
        self.n0 = initial

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.monotonic() - self.t_last >= self.every:
            self._line()

    def set_description(self, desc: str) -> None:
        self.desc = desc

    def set_postfix(self, ordered_dict=None, **kw) -> None:
        self.postfix = {**(ordered_dict or {}), **kw}

    def _line(self) -> None:
        if self.disable:
            return
        now = time.monotonic()
        self.t_last = now
        rate = (self.n - self.n0) / max(now - self.t0, 1e-9)
        of = f"/{self.total}" if self.total else ""
        post = "".join(f" {k}={v}" for k, v in self.postfix.items())
        print(f"{time.strftime('%H:%M:%S')} {self.desc}: {self.n}{of} {self.unit} ({rate:.3g} {self.unit}/s){post}",
              file=self.file, flush=True)

    def close(self) -> None:
        if self.n != self.n0 or self.total == 0:
            self._line()


def progress_bar(**kw):
    """tqdm where stderr is a terminal, ``PlainProgress`` elsewhere (same arguments) or where
    ``TCMRL_PLAIN_PROGRESS=1`` (parallel workers sharing one terminal)."""
    import os

    if sys.stderr.isatty() and os.environ.get("TCMRL_PLAIN_PROGRESS") != "1":
        from tqdm.auto import tqdm

        return tqdm(dynamic_ncols=True, **kw)
    return PlainProgress(**kw)
