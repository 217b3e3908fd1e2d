"""``python -m ColonTextureLib.cli``: the ``colontexture`` command."""

from . import entry

if __name__ == "__main__":
    raise SystemExit(entry())
