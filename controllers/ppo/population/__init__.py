"""The population trainer: K PPO members of one network shape in one process, their
forward, backward and optimiser steps batched over a leading member dimension
(:mod:`controllers.ppo.population.trainer`)."""

from controllers.ppo.population.members import (
    MEMBER_SCALARS,
    SHARED_FIELDS,
    MemberSpec,
    check_members,
    member_name,
)
from controllers.ppo.population.trainer import PopulationTrainer, train_population

__all__ = ["MEMBER_SCALARS", "SHARED_FIELDS", "MemberSpec", "PopulationTrainer",
           "check_members", "member_name", "train_population"]
