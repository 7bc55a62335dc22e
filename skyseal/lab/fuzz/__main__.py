"""``python -m skyseal.lab.fuzz TARGET ...``: one target under atheris (see ``_child``)."""

from skyseal.lab.fuzz._child import main

if __name__ == "__main__":  # imported (e.g. by a package walk) it must not run
    main()
