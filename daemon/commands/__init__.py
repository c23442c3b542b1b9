"""The ``idcmmd`` subcommands, one module each, named as the command.

Every module has ``register(subparsers)``, which adds the command's parser and
sets ``run``, and ``run(args) -> int``, the exit status (0 done, 1 failed,
2 bad usage or configuration). Importing a module only defines things: Zenoh,
the solvers and the bridges are imported inside ``run``.
"""
