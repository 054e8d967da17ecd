"""World models whose latent space carries the safety filter."""

from anysafe_trl.world_models.loss import RSSMWorldModelLoss
from anysafe_trl.world_models.rssm import RSSMImagination, RSSMWorldModel
from anysafe_trl.world_models.rssm_config import RSSMConfig
from anysafe_trl.world_models.world_model_training import (
    WorldModelTrainingConfig,
    load_world_model,
    train_world_model,
)

__all__ = [
    "RSSMConfig",
    "RSSMImagination",
    "RSSMWorldModel",
    "RSSMWorldModelLoss",
    "WorldModelTrainingConfig",
    "load_world_model",
    "train_world_model",
]
