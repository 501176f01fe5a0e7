"""The root command group of ``mpa``: list options take several values after one flag, and an
MPAError is one line on stderr and exit 2."""

from __future__ import annotations

import typer
from typer.core import TyperGroup

from mpa.errors import MPAError


def expand_lists(command, ctx, args: list[str]) -> list[str]:
    """``--agents A B C`` -> ``--agents A --agents B --agents C`` for every option of the
    invoked command that takes several values: the first word after the flag is always its
    value (as click reads it), further words are values until the next option (``-...``)."""
    i = 0
    while hasattr(command, "get_command") and i < len(args):  # walk down groups to the invoked command
        sub = command.get_command(ctx, args[i]) if not args[i].startswith("-") else None
        if sub is None:
            return args
        command, i = sub, i + 1
    # options (not arguments) declared with several values
    multi = {o for p in getattr(command, "params", ()) if getattr(p, "multiple", False) for o in p.opts if o[:1] == "-"}
    out, flag = list(args[:i]), None
    for j, word in enumerate(args[i:], i):
        if word == "--":
            return out + args[j:]
        if word.startswith("-"):
            flag = word if word in multi else None
            out.append(word)
        elif flag is not None and out[-1] != flag:
            out += [flag, word]  # a further value of a list option
        else:
            out.append(word)
    return out


class _Group(TyperGroup):
    """The CLI's top group: list options take several values after one flag (``expand_lists``);
    any MPAError that reaches it (from this process or a worker) is one line ``error: ...`` on
    stderr and exit 2, never a traceback; other exceptions are bugs and keep their traceback."""

    def parse_args(self, ctx, args):
        return super().parse_args(ctx, expand_lists(self, ctx, list(args)))

    def invoke(self, ctx):
        from mpa.threads import configure

        configure()  # threads sized to this process's cores, idle OpenMP threads spin only briefly (issue 15)
        try:
            return super().invoke(ctx)
        except MPAError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


app = typer.Typer(
    cls=_Group, add_completion=False, no_args_is_help=True, help="MPA: closed-loop simulation, scoring and scenes."
)
