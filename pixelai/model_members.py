"""Members of a composite forward model (the fusion, the ensemble), loaded by name with their options."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def member_names(members: str | Sequence[str], composite: str) -> list[str]:
    """The members' model names from a sequence or a comma-separated string; ValueError if empty or
    naming the composite itself."""
    names = [m.strip() for m in members.split(",")] if isinstance(members, str) else list(members)
    if not names or any(not n or n == composite for n in names):
        raise ValueError(f"Expected members as forward model names other than {composite!r}; got {members!r}")
    return names


def split_member_options(names: list[str], member_options: dict, composite: str, own: Sequence[str]) -> list[dict]:
    """Each member's options from "MEMBER.KEY": VALUE, MEMBER a member's name or its position from 0
    (which tells apart members of one name); ValueError on any other key. own: the composite's own
    option names, for the message."""
    per_member: list[dict] = [{} for _ in names]
    for key, value in member_options.items():
        member, dot, option = key.partition(".")
        if member.isdigit() and int(member) < len(names):
            index = int(member)
        elif names.count(member) == 1:
            index = names.index(member)
        else:
            index = None
        if not dot or not option or index is None:
            hint = (f"; {member!r} names {names.count(member)} members, so give its position (0-{len(names) - 1}) "
                    "instead" if names.count(member) > 1 else "")
            raise ValueError(f"Expected {composite} options {', '.join(repr(o) for o in own)} or MEMBER.KEY with "
                             f"MEMBER one of {names} or a position 0-{len(names) - 1}; got {key!r}{hint}")
        per_member[index][option] = value
    return per_member


def load_members(names: list[str], per_member: list[dict]) -> list:
    """load_forward_model(name, **options) for each member."""
    from .registry import load_forward_model

    return [load_forward_model(n, **options) for n, options in zip(names, per_member)]


def check_members(members) -> list:
    """The members as a list; ValueError unless they are one or more ForwardModels of one
    joint_names and image_shape."""
    from .forward_model import ForwardModel

    if isinstance(members, (ForwardModel, str)) or not isinstance(members, Iterable):
        raise ValueError(f"Expected a sequence of pixelai.ForwardModel members (one model in a list: [model]); "
                         f"got {type(members).__name__}")
    members = list(members)
    if not members or not all(isinstance(m, ForwardModel) for m in members):
        raise ValueError(f"Expected one or more pixelai.ForwardModel members; got "
                         f"{[type(m).__name__ for m in members]}")
    for m in members[1:]:
        if tuple(m.joint_names) != tuple(members[0].joint_names) or tuple(m.image_shape) != tuple(members[0].image_shape):
            raise ValueError(f"Expected members of one joint_names and image_shape; got {tuple(members[0].joint_names)}, "
                             f"{tuple(members[0].image_shape)} and {tuple(m.joint_names)}, {tuple(m.image_shape)}")
    return members


def member_floats(values, name: str, count: int) -> tuple[float, ...]:
    """One float per member from a sequence, or a comma-separated string of them (a command-line option)."""
    if isinstance(values, str):
        values = [v for v in values.split(",") if v.strip()]
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"Expected {name} as {count} numbers (a sequence or 'a,b,...'); got {values!r}") from None
    if len(out) != count:
        raise ValueError(f"Expected {name} with one value per member ({count}); got {len(out)}: {out}")
    return out
