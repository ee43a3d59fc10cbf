"""What differs between the two networks; `training.train` runs either through the same steps.

Each task module (`skin`, `seg`) offers, for its config (`training.config.SkinConfig` / `SegConfig`):

    preprocess_options(config) -> (PreprocessOptions of training, of validation)
    training_groups(records) -> list of list of record    one group per training mesh (its cage offsets)
    build_model(config) -> torch module                  SkinNet or SegNet, freshly initialised
    step_loss_factory(config, device) -> step_loss        ``step_loss(model, sample, rng) -> {"loss", ...}``
    validation_metrics(model, val_set) -> dict            validation metrics of the model
    BEST_KEY : str                                        the validation entry the best epoch minimises
    parity(model, checkpoint path, val_set) -> dict       torch against the engine's numpy network
"""

from training.tasks import seg, skin

TASKS = {"skin": skin, "seg": seg}
