"""The experiments behind ``sostiae-jax reproduce``; each module has ``run(out_dir, quick)``.

``table1`` (the paper's Table 1 and Figures 1-3), ``astrom`` (PI on 1/(s+1)^3 against
Astrom's benchmark), ``design_grid`` (Ts x PO heatmaps), ``plant_family`` (a test batch in the
style of Astrom and Hagglund 2004, against SIMC), ``user_target`` (a target given as samples),
``load_tradeoff`` (servo against regulator with a load weight), ``sampling`` (a sampled PID as
the sample time grows) and ``robust`` (one controller for a plant family).
Each writes CSV and PNG files to its output folder and returns a summary dict.
"""

EXPERIMENTS = (
    "table1",
    "astrom",
    "design_grid",
    "plant_family",
    "user_target",
    "load_tradeoff",
    "sampling",
    "robust",
)


def main(name: str, argv: list[str] | None = None) -> None:
    """Command line of one experiment: ``python experiments/NAME.py [--out DIR] [--quick]``."""
    import argparse
    import importlib

    module = importlib.import_module(f"{__name__}.{name}")
    parser = argparse.ArgumentParser(
        prog=f"experiments/{name}.py", description=(module.__doc__ or "").splitlines()[0]
    )
    parser.add_argument("--out", default="results", help="output folder (default ./results)")
    parser.add_argument("--quick", action="store_true", help="the small form the tests run")
    args = parser.parse_args(argv)
    summary = module.run(args.out, quick=args.quick)
    print(summary["text"])
    print("wrote", ", ".join(summary["files"]))
