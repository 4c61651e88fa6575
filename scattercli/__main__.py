"""``python -m scattercli``: the same command line as ``scatter-recon`` (what torchrun launches with -m)."""

from .main import main

if __name__ == "__main__":
    main()
