from sb3_marl.rec_maddpg.policies import MlpLstmPolicy, RecurrentCritic
from sb3_marl.rec_maddpg.rec_maddpg import RecMADDPG

__all__ = ["MlpLstmPolicy", "RecMADDPG", "RecurrentCritic"]
