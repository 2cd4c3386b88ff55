"""``armd view``: the arm in a browser, live (a client program, never inside the daemon)."""
