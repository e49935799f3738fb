"""The application: the Python API, input files, reports, figures, the Jupyter explorer
and the command line."""
