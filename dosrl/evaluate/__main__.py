"""``python -m dosrl.evaluate``: the Monte Carlo command (see :mod:`dosrl.cli.evaluate`)."""

from dosrl.cli.evaluate import main

if __name__ == "__main__":
    main()
