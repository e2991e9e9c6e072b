"""The one minibatch training loop that every hmlfd model uses."""

import torch
from tqdm import tqdm


def fit(model, x, y, loss_fn, epochs, batch, lr, desc, seed, clip_norm: float | None = None,
        cosine: bool = False):
    """Adam on shuffled minibatches of (x, y), loss_fn(model(x[idx]), y[idx]), with a progress bar;
    returns the mean loss of each epoch and leaves the model in eval mode. `clip_norm` clips the
    gradient's norm (a recurrent model's occasional huge step); `cosine` anneals the rate to 0."""
    torch.manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(epochs, 1)) if cosine else None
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
            if clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), clip_norm)
            optimizer.step()
            total += loss.item() * len(idx)
        losses.append(total / max(len(x), 1))
        if schedule is not None:
            schedule.step()
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    model.eval()
    return losses
