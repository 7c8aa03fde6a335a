"""The command line: one module per ``darhp`` command, turning arguments into calls of the library."""
