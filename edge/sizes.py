"""Image sizes written as WxH (512x424): one parser for every option and config key that takes one."""
from __future__ import annotations

#: the smallest side an image size may have
MIN_SIDE = 8


def parse_size(text: str, where: str = "--size") -> tuple[int, int]:
    """(width, height) from 'WxH'; ValueError naming ``where`` for anything else or a side under 8."""
    try:
        w, h = (int(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"{where}: expected WxH such as 512x424, got {text!r}") from None
    if w < MIN_SIDE or h < MIN_SIDE:
        raise ValueError(f"{where}: {w}x{h} is too small (at least {MIN_SIDE}x{MIN_SIDE})")
    return w, h


def size_arg(text: str) -> tuple[int, int]:
    """parse_size as an argparse type (the option's name comes from argparse)."""
    import argparse

    try:
        return parse_size(text, "size")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("size: ")) from None
