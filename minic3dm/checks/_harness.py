"""What every checker shares: calling the student's function safely and explaining a mismatch.

A checker feeds the student's function and the library's the same seeded inputs and compares
the outputs. On a mismatch the message names the input, the worst entry (expected vs got) and,
when the wrong answer equals what a typical mistake produces (each checker lists its
``mistakes`` as ``(hint, wrong_answer)`` pairs), that likely cause.
"""
from __future__ import annotations

import inspect
from typing import Callable, Iterable

import torch


class CheckFailed(AssertionError):
    """A student's function gave a wrong answer; the message says on which input and why."""


def accepts(fn: Callable, name: str) -> bool:
    """True when ``fn`` takes a parameter ``name`` (or ``**kwargs``): optional arguments of the
    library signature are only exercised when the student's function has them."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.name == name or p.kind is p.VAR_KEYWORD for p in params)


def call(fn: Callable, case: str, *args, **kwargs):
    """``fn(*args, **kwargs)`` on clones of the tensors (so in-place edits cannot change what
    the library is compared with); NotImplementedError propagates (not attempted), any other
    exception becomes a CheckFailed naming the input."""
    args = [a.clone() if isinstance(a, torch.Tensor) else a for a in args]
    kwargs = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}
    try:
        return fn(*args, **kwargs)
    except NotImplementedError:
        raise
    except Exception as error:  # a student's bug can raise anything; report it, do not crash
        raise CheckFailed(f"on {case}: raised {type(error).__name__}: {error}") from error


def as_tensor(got, case: str, shape: tuple, what: str = "the result") -> torch.Tensor:
    """The student's output as a float64 tensor of ``shape``, else CheckFailed."""
    if isinstance(got, (int, float)) and shape == ():
        got = torch.tensor(float(got))
    if not isinstance(got, torch.Tensor):
        try:
            got = torch.as_tensor(got)
        except Exception:
            raise CheckFailed(f"on {case}: {what} must be a tensor of shape {shape}, got "
                              f"{type(got).__name__}") from None
    if tuple(got.shape) != tuple(shape):
        raise CheckFailed(f"on {case}: {what} must have shape {tuple(shape)}, got {tuple(got.shape)}")
    got = got.detach().to("cpu", torch.float64)
    if not torch.isfinite(got).all():
        raise CheckFailed(f"on {case}: {what} contains NaN or inf (a division by zero?)")
    return got


def _fmt(x: torch.Tensor) -> str:
    return f"{x.item():.6g}" if x.numel() == 1 else str([round(v, 5) for v in x.flatten().tolist()][:6])


def is_close(got: torch.Tensor, expected: torch.Tensor, atol: float, rtol: float) -> bool:
    got, expected = torch.as_tensor(got, dtype=torch.float64), torch.as_tensor(expected, dtype=torch.float64)
    return got.shape == expected.shape and bool(((got - expected).abs() <= atol + rtol * expected.abs()).all())


def compare(got, expected: torch.Tensor, case: str, *, atol: float, rtol: float = 0.0,
            what: str = "the result", mistakes: Iterable[tuple[str, Callable[[], torch.Tensor]]] = ()) -> None:
    """Raises CheckFailed unless ``|got - expected| <= atol + rtol |expected|`` everywhere.

    Args:
        got: the student's output (converted with ``as_tensor``).
        expected: the library's output.
        case: a few words naming the input, quoted in the message.
        atol, rtol: tolerances (each checker justifies its own).
        what: the name of the compared output.
        mistakes: ``(hint, wrong)`` pairs; ``wrong()`` is what a typical mistake returns, and
            the first one the student's output matches gives the "likely cause".
    """
    expected = torch.as_tensor(expected).detach().to("cpu", torch.float64)
    got = as_tensor(got, case, tuple(expected.shape), what)
    error = (got - expected).abs() - rtol * expected.abs()
    if (error <= atol).all():
        return
    worst = int(error.flatten().argmax())
    index = tuple(int(i) for i in torch.unravel_index(torch.tensor(worst), expected.shape)) if expected.dim() else ()
    where = f" at index {index}" if index else ""
    message = (f"on {case}: {what}{where} expected {expected.flatten()[worst].item():.6g}, got "
               f"{got.flatten()[worst].item():.6g}")
    if expected.numel() > 1:
        message += f" (expected {_fmt(expected)}, got {_fmt(got)})"
    for hint, wrong in mistakes:
        try:
            value = wrong()
            # A mistake that gives the right answer on this input says nothing about the cause.
            matches = (is_close(got, value, atol=10 * atol, rtol=max(10 * rtol, 1e-3))
                       and not is_close(expected, value, atol=10 * atol, rtol=max(10 * rtol, 1e-3)))
        except Exception:
            matches = False
        if matches:
            message += f". Likely cause: {hint}"
            break
    raise CheckFailed(message)


def require(condition: bool, message: str) -> None:
    """CheckFailed(message) unless condition: for properties without a single right answer."""
    if not condition:
        raise CheckFailed(message)
