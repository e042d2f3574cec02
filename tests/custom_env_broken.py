"""A user's module that fails while it imports (the lab must quote this line, not a traceback)."""

raise RuntimeError("the simulator licence file is missing")
