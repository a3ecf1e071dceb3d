"""``python -m gtfp.eval``: the command of :mod:`gtfp.pipeline.eval_command` (``--help`` lists its options).

An entry point, like the recipes: it may import from the pipeline layer, which nothing in ``gtfp.eval`` does.
"""
from gtfp.command import run_command
from gtfp.pipeline.eval_command import main

if __name__ == "__main__":
    run_command("python -m gtfp.eval", main)
