"""surfpatch's benchmarks: each module is a command, run from the repository's root as
``python -m benchmarks.NAME`` (``--help`` says what it measures), that writes its numbers
to ``results/``; the README's figures come from those files.  They import surfpatch's
public names and each other as modules of this package (``tests/test_layers.py``)."""
