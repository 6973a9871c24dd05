"""Log filters the entry points install on the root logger's handlers."""

from __future__ import annotations

import logging


class QuietLibraries(logging.Filter):
  """Keep INFO from our code and warnings from everyone; drop orbax's INFO (it logs a dozen
  lines per checkpoint save or restore)."""

  def filter(self, record):
    return record.levelno >= logging.WARNING or "/orbax/" not in record.pathname
