from sb3_marl.rec_maddpg.policies import MlpLstmPolicy, RecurrentActors, RecurrentCritic
from sb3_marl.rec_maddpg.rec_maddpg import RecMADDPG

__all__ = ["MlpLstmPolicy", "RecMADDPG", "RecurrentActors", "RecurrentCritic"]
