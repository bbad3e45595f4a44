"""An exponential moving average of a network's weights (``train.ema_decay``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from ropnet_core.errors import CheckpointError

__all__ = ['WeightAverage']


class WeightAverage:
    """Exponential moving average of a network's parameters.

    After ``n`` updates the decay is ``min(decay, (1 + n) / (10 + n))``, so the first updates
    follow the weights closely. The average is kept in the parameters' dtype (fp32; bf16
    autocast leaves them so) on the network's device; :meth:`model` returns an eager network
    that holds it (for validation and ``last_ema.pt``); the buffers are the source's.

    Args:
        model: the network being trained (its parameters are read, never written).
        decay: the decay ``d`` of ``average = d * average + (1 - d) * weights``, in [0, 1).
        factory: makes an eager network of the same architecture (default: ``type(model)``
            called with ``model.config``).
    """

    def __init__(
        self, model: nn.Module, decay: float, factory: Callable[[], nn.Module] | None = None
    ) -> None:
        self.source = model
        self.decay = decay
        self.updates = 0
        self.names = [name for name, _ in model.named_parameters()]
        self.params = [p for _, p in model.named_parameters()]
        self.average = [p.detach().clone() for p in self.params]
        self.factory = factory or (lambda: type(model)(model.config))
        self._model: nn.Module | None = None

    def update(self) -> None:
        """Move the average towards the current weights (after an optimiser step)."""
        decay = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        with torch.no_grad():
            torch._foreach_lerp_(self.average, self.params, 1.0 - decay)
        self.updates += 1

    def model(self) -> nn.Module:
        """An eager network holding the average (buffers copied from the source)."""
        if self._model is None:
            self._model = self.factory().to(self.average[0].device)
        state = dict(self.source.state_dict())
        state.update(zip(self.names, self.average))
        self._model.load_state_dict(state)
        return self._model

    def state_dict(self) -> dict[str, Any]:
        return {
            'updates': self.updates,
            'decay': self.decay,
            'average': {
                name: t.detach().cpu().clone() for name, t in zip(self.names, self.average)
            },
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output.

        Raises:
            CheckpointError: the stored average lacks parameters of this network.
        """
        stored = state['average']
        missing = sorted(set(self.names) - set(stored))
        if missing:
            raise CheckpointError(
                f'the stored moving average lacks {len(missing)} parameters (first: {missing[0]})'
            )
        with torch.no_grad():
            for name, tensor in zip(self.names, self.average):
                tensor.copy_(stored[name])
        self.updates = int(state['updates'])
