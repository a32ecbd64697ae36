"""Write one whole image sequence of the LV tracking study as VTK volumes, for a viewer or another tracker.

``python -m studies.lv_tracking.export OUT [--snr DB] [--seed K] [--quick]`` writes, per frame k = 1 ... F,
``noisy_KKK.vti`` (the image the trackers see: the same noise draw as the study's sequence (SNR, seed)),
``clean_KKK.vti`` (before noise), and ``noisy.pvd`` / ``clean.pvd`` time series (ms). The study itself
keeps only the Fig. 4 frames (results/lv_tracking/paraview/): a whole sequence is about 18 MB per draw.
The truth and clean images come from the study's cache (results/_cache), computed when absent.
"""

import argparse
from pathlib import Path

from tqdm import tqdm

from meshfree.imaging import volume
from studies import config as configuration
from studies.lv_tracking import images, tracking
from studies.lv_tracking import truth as truth_module
from studies.output import REPO, write_pvd

HERE = Path(__file__).resolve().parent


def export(cfg, truth, clean, grid, snr_db, seed, folder):
    """Write the sequence (snr_db, seed) into ``folder``; returns the noisy files' paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = tracking.noise_rng(cfg, snr_db, seed)
    entries = {"noisy": [], "clean": []}
    for k in tqdm(range(truth.frames), desc="export", disable=None):
        image, _ = images.noisy(cfg, clean[k], snr_db, rng)
        for kind, data in (("noisy", image), ("clean", clean[k])):
            name = f"{kind}_{k + 1:03d}.vti"
            volume.write_vti(folder / name, data.astype("float32"), grid)
            entries[kind].append((float(truth.times[k]), name))
    for kind, items in entries.items():
        write_pvd(folder / f"{kind}.pvd", items)
    return [folder / f for _, f in entries["noisy"]]


@configuration.command
def main(argv=None):
    from studies.lv_tracking import study
    parser = argparse.ArgumentParser(prog="python -m studies.lv_tracking.export", description=__doc__.splitlines()[0])
    parser.add_argument("out", help="folder to write the volumes into (created)")
    parser.add_argument("--snr", type=float, default=None, help="SNR in dB (default: the paper's, image.paper_snr_db)")
    parser.add_argument("--seed", type=int, default=0, help="noise draw (default 0: the study's first)")
    parser.add_argument("--quick", action="store_true", help="the quick run's coarse truth and few frames")
    parser.add_argument("--config", default=str(HERE / "config.toml"), help="the study's configuration")
    args = parser.parse_args(argv)
    cfg = configuration.load(args.config, HERE / "config.toml")
    configuration.check_rules(cfg, study.RULES)
    if args.seed < 0:
        raise configuration.ConfigError("--seed must be >= 0")
    truth = truth_module.compute(cfg, args.quick, REPO / "results" / "_cache")
    grid = images.image_grid(cfg, truth)
    clean = study.clean_sequence(cfg, args.quick, truth, grid, 1)
    snr = cfg["image"]["paper_snr_db"] if args.snr is None else args.snr
    export(cfg, truth, clean, grid, snr, args.seed, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
