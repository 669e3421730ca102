# Experiment 1 as the paper ran it: "the GRU layer used in the original has been replaced with
# an LSTM layer". Same as exp1_qmix_gru.yaml otherwise.
base: exp1_qmix_gru.yaml
description: QMIX, LSTM agent (RnnPolicy, the paper's variant), simple_spread N=3
policy_kwargs: {rnn_type: lstm}
