"""Training sources beyond the shared character folder, each into the one character cache format.

Every source is a module here (`anny`, `zero_ad`, `supertuxkart`, `minetest`, `cube`) with the same
interface, so `python -m training.data.build_all` can fetch and build all of them the same way:

    SOURCE : str               id prefix of the source's characters ("anny", "0ad", "stk", ...)
    LICENCE : str              licence of what the characters are made from (SPDX-like: "CC0-1.0")
    GENERATED : bool           True when the weights come from a generator, not an artist's painting
    ATTRIBUTION : str          who to credit (empty for CC0); CC-BY/CC-BY-SA sources must say it

    fetch(downloads: Path, log) -> Path
        Get the raw material (apt-get download into `downloads`, pip, a folder already on disk),
        idempotent: a second call finds what the first one fetched and downloads nothing.
        Returns the folder `build` reads.

    build(root: Path, cache_dir: Path, *, seed: int, limit: int | None, log) -> list of dict
        Write one character .npz per rig with `training.data.character.save_character` into
        `cache_dir / SOURCE_FOLDER` (one sub-folder per source, so sources never collide), and return
        one index entry per character, in a deterministic order:
            {"id": "<SOURCE>/<stable name>", "status": "ok" | "failed", "reason": str (when failed),
             "cache_file": "<sub-folder>/<file>.npz" (relative to cache_dir; None when failed),
             "family": "<SOURCE>/<family key>"  (one rig of one source, one body with all its props:
                                                  characters of one family never straddle subsets),
             "source": SOURCE, "licence": ..., "generated": bool, "humanoid": bool,
             plus `training.data.build.summary(character)`}
        Resumable: a character whose cache file already exists (same name, same version) is not
        rebuilt. Deterministic for a given `seed`. `limit` caps how many characters are built (smoke run).
        `log(message)` reports progress.

The characters follow `training.data.character` exactly (unit-box rest pose, (n,B) weights whose rows
sum to 1, bone heads/tails/parents, `carries_weight`, pose matrices of sampled frames where the source
has an animation or a pose generator, meta with at least "source", "load_seconds" and "notes").
"""
