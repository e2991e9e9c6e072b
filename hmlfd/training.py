"""The one minibatch training loop that every hmlfd model uses."""

import torch
from tqdm import tqdm


def fit(model, x, y, loss_fn, epochs, batch, lr, desc, seed):
    """Adam on shuffled minibatches of (x, y), loss_fn(model(x[idx]), y[idx]), with a progress bar;
    returns the mean loss of each epoch and leaves the model in eval mode."""
    torch.manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    losses = []
    bar = tqdm(range(epochs), desc=desc, unit="epoch", dynamic_ncols=True)
    for _ in bar:
        order = torch.randperm(len(x))
        total = 0.0
        for i in range(0, len(x), batch):
            idx = order[i:i + batch]
            optimizer.zero_grad()
            loss = loss_fn(model(x[idx]), y[idx])
            loss.backward()
            optimizer.step()
            total += loss.item() * len(idx)
        losses.append(total / max(len(x), 1))
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    model.eval()
    return losses
