"""QMIX algorithm, policies and mixers."""

from sb3_qmix.qmix.policies import AttnPolicy, MlpPolicy, QMIXPolicy, RnnPolicy
from sb3_qmix.qmix.qmix import QMIX

__all__ = ["QMIX", "AttnPolicy", "MlpPolicy", "QMIXPolicy", "RnnPolicy"]
