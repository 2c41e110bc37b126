"""What every checker shares: calling the student's function safely and explaining a mismatch.

A checker feeds the student's function and the library's the same seeded inputs and compares
the outputs. On a mismatch the message names the input, the worst entry (expected vs got) and,
when the wrong answer equals what a typical mistake produces (each checker lists its
``mistakes`` as ``(hint, wrong_answer)`` pairs), that likely cause.

Two rules hold for every exercise. A solution may not call the library function it replaces
(``refusing``: ``call`` watches which functions the student's call enters). And the optional
arguments of the library signature are part of the exercise: a checker tests them whatever the
student's signature, after ``require_parameters`` has asked for them by name.
"""
from __future__ import annotations

import importlib
import inspect
import sys
from contextlib import contextmanager
from types import CodeType
from typing import Callable, Iterable, Iterator

import torch


class CheckFailed(AssertionError):
    """A student's function gave a wrong answer; the message says on which input and why."""


# ----------------------------------------------------------------------------- the library a solution may not call

#: code object -> public name of the library functions the running check refuses (set by ``refusing``)
_refused: dict[CodeType, str] = {}


def library_function(name: str) -> Callable:
    """The library function of a dotted name, e.g. ``"minic3dm.losses.ray_projection_loss"``."""
    module, _, attribute = name.rpartition(".")
    return getattr(importlib.import_module(module), attribute)


@contextmanager
def refusing(names: Iterable[str]) -> Iterator[None]:
    """While active, ``call`` refuses a student's function whose call enters one of the library
    functions ``names`` (dotted names): the ones the exercise asks the student to write.

    The watch is on the functions' code, not on their names, so every way of reaching them
    counts: an alias (``from minic3dm.losses import ray_projection_loss as mine``), the same
    function re-exported by another module, a library function that calls it (``geometry.project``
    calls ``project_orthographic``). Library helpers the exercise builds on are not watched.
    """
    global _refused
    previous = _refused
    _refused = {library_function(name).__code__: name for name in names}
    try:
        yield
    finally:
        _refused = previous


def _refusal(name: str) -> CheckFailed:
    return CheckFailed(f"your solution calls {name}, the function this exercise asks you to write (directly or "
                       "through another library function); write it from the operations it is made of")


def require_parameters(fn: Callable, names: Iterable[str], signature: str) -> None:
    """CheckFailed unless ``fn`` takes every parameter in ``names`` (or ``**kwargs``): the checker
    calls the student's function with the optional arguments of the library signature, so the
    solution must keep them. A function whose signature cannot be read is let through (the
    call itself then says what is wrong)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    missing = [n for n in names if n not in params]
    if missing:
        listed = ", ".join(f"`{n}`" for n in missing)
        raise CheckFailed(f"your function has no parameter {listed}; keep the signature {signature}: the check "
                          f"calls it with {listed} too")


def call(fn: Callable, case: str, *args, **kwargs):
    """``fn(*args, **kwargs)`` on clones of the tensors (so in-place edits cannot change what
    the library is compared with); NotImplementedError propagates (not attempted), any other
    exception becomes a CheckFailed naming the input, and so does a call that entered a
    function ``refusing`` watches.

    The watch is a profile hook (``sys.setprofile``) for the duration of the call only, which
    records the watched code objects it sees start; it is skipped when another profiler is
    installed, which it would displace.
    """
    args = [a.clone() if isinstance(a, torch.Tensor) else a for a in args]
    kwargs = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}
    watched, entered = dict(_refused), []

    def watch(frame, event, arg):
        if event == "call" and frame.f_code in watched:
            entered.append(watched[frame.f_code])

    watching = bool(watched) and sys.getprofile() is None
    failure = None
    if watching:
        sys.setprofile(watch)
    try:
        result = fn(*args, **kwargs)
    except NotImplementedError:
        if not entered:
            raise
    except Exception as error:  # a student's bug can raise anything; report it, do not crash
        failure = error
    finally:
        if watching:
            sys.setprofile(None)
    if entered:
        raise _refusal(entered[0])
    if failure is not None:
        raise CheckFailed(f"on {case}: raised {type(failure).__name__}: {failure}") from failure
    return result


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
