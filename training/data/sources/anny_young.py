"""Young dressed bodies from the PyPI package `anny` (toddlers to children), as training characters.

    python -m training.data.sources.anny_young --cache out/characters --limit 4

The same generator as `training.data.sources.anny` (bodies, rigs, outfits, poses, mesh variation),
with the age drawn from `AGES` (anny's 0 is a baby, 1/3 a child) instead of the adult range. Why a
source of its own: the segmentation network meets stylised characters (big heads, short limbs, stout
bodies: the game characters users bring) far worse than realistic ones (docs/TRAINING.md), and a
young body has those proportions with real anatomy and the rig's own weights, where
`training.data.augment.stylise_character` only scales a body's parts. As a source of its own it has its
own per-source cap and weight in training (`--limit-per-source`, `--source-weights anny_young=...`),
so what it adds is measured apart from the adult bodies. Measured: it did not help (docs/TRAINING.md,
"Young bodies"), so `training.data.build_all` builds it only when `--only` names it (`OPT_IN`).

Ids `anny_young/<rig>/<number>`, files `anny_young/<rig>/<number>-young-...` (their names name the
characters in training, so they differ from the adults'), family `anny/<rig>` (the same rig as the
adult bodies; generated characters only ever train), random draws apart from the adults' (`STREAM`).
"""

from training.data.sources import anny

SOURCE = "anny_young"
SOURCE_FOLDER = "anny_young"
LICENCE = anny.LICENCE
GENERATED = anny.GENERATED
ATTRIBUTION = anny.ATTRIBUTION
AGES = (0.0, 0.25)
RIGS = {rig: 24 for rig in anny.RIGS}
STREAM = (1,)
BAND = anny.Band(source=SOURCE, folder=SOURCE_FOLDER, rigs=RIGS, ages=AGES, stream=STREAM, tag="-young")


def fetch(downloads, log=print):
    """`anny.fetch`: the same package, assets and model cache (downloads/anny)."""
    return anny.fetch(downloads, log)


def build(root, cache_dir, *, seed=0, limit=None, log=print):
    """`anny.build` with this source's `BAND` (see `training.data.sources`)."""
    return anny.build(root, cache_dir, seed=seed, limit=limit, log=log, band=BAND)


def main(argv=None):
    """`anny.main` with this source's `BAND`."""
    anny.main(argv, band=BAND, description=__doc__)


if __name__ == "__main__":
    main()
