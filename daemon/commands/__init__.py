"""The ``idcmmd`` subcommands, one module each, named as the command.

Every module has ``register(subparsers)``, which adds the command's parser and
sets ``run``, and ``run(args) -> int``, the exit status (0 done; a refusal or
a failure is raised as :mod:`idcmm.daemon.errors`' UsageError, exit 2, or
Failure, exit 1). Importing a module only defines things: Zenoh, the solvers
and the bridges are imported inside ``run``.
"""

from __future__ import annotations

import argparse
from typing import TypeAlias

#: What ``register`` is given: the ``idcmmd`` parser's subcommands.
Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
