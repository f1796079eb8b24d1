"""``python -m jaxbiped.cli``: the same as ``python -m jaxbiped`` (``entry``)."""
from jaxbiped.cli import entry

if __name__ == "__main__":  # not in a spawned worker process (which imports this module under another name)
    entry()
