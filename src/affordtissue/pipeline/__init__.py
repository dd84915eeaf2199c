"""The command layer: one module per `affordtissue` command, each DVC stage's code among them
(`add_arguments(parser)` and `run(args)`, over the library layers; cli.py is the table).
"""
