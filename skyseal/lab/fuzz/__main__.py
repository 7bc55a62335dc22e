"""``python -m skyseal.lab.fuzz TARGET ...``: one target under atheris (see ``_child``)."""

from skyseal.lab.fuzz._child import main

main()
