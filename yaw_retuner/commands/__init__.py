"""The command-line's commands, one module each with `NAME`, `HELP`, `add_arguments(parser)` and `run(args)`
(registered in cli.py's COMMANDS, as ros2cli registers its verbs)."""
