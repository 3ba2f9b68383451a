"""``python -m dosrl``: see :mod:`dosrl.cli.solve`."""

from dosrl.cli.solve import main

if __name__ == "__main__":
    main()
