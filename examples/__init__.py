"""Examples of using mbplan on a user's own problems (not part of the installed package)."""
