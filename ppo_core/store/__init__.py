"""What lasts on disk: the SQLite run store, its backups, checkpoint files and their history, and the
markers that tell which process owns a run.
"""
