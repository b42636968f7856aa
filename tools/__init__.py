"""The Python tools beside the runtime, one folder per purpose (tools/README.md). A script run by its path puts the
repository root on sys.path, so the tools import one another as tools.<folder>.<module>."""
