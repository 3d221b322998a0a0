# Plain MLP novice trained by TorchRL's BCLoss (MSE on the expert's command).
kind: mlp
features: paper
num_cells: [64, 64]
epochs: 300
lr: 3.0e-3
