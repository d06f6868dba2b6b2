"""One module per ``mirrorlimb`` subcommand: ``run(args) -> int`` (+ ``add_arguments``)."""
