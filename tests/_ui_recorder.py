"""A stand-in for ``bpy.types.UILayout`` that records what a panel's ``draw()`` gives it.

Headless Blender has no window, so panels never draw. :func:`draw_panel` calls a panel's
``draw(self, context)`` with ``self.layout`` a :class:`Layout` that

* accepts only the attributes and keyword arguments the real ``UILayout`` has (read from its
  RNA), so a misspelt ``row.enabeld`` or ``label(txt=...)`` fails;
* checks ``prop(data, name)`` against ``data.bl_rna.properties`` and ``operator(idname)``
  against the registered operators, and the attributes set on the returned operator
  properties against that operator's RNA, so a typo in a property or operator name fails;
* records every label, prop, operator and progress call with its *effective* state: enabled
  and active only if every enclosing layout is, alert if any is, the nearest operator context.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import bpy

_RNA = bpy.types.UILayout.bl_rna
_ATTRS = {p.identifier for p in _RNA.properties if p.identifier != "rna_type"}
_FUNCS = {f.identifier: {p.identifier for p in f.parameters} for f in _RNA.functions}


@dataclass
class Call:
    kind: str                   # "label", "prop", "operator", "progress", "separator", ...
    args: dict
    enabled: bool
    active: bool
    alert: bool
    operator_context: str
    props: dict = field(default_factory=dict)   # operator properties set by the panel

    @property
    def text(self) -> str:
        return self.args.get("text", "")


class OperatorProps:
    """Stands in for the ``OperatorProperties`` that ``layout.operator()`` returns."""

    def __init__(self, idname: str, record: dict):
        mod, name = idname.split(".")
        try:
            rna = getattr(getattr(bpy.ops, mod), name).get_rna_type()
        except (AttributeError, KeyError):
            raise AssertionError(f"layout.operator({idname!r}): no such operator is registered") from None
        object.__setattr__(self, "_names", {p.identifier for p in rna.properties})
        object.__setattr__(self, "_record", record)
        object.__setattr__(self, "_idname", idname)

    def __setattr__(self, name, value):
        if name not in self._names:
            raise AttributeError(f"operator {self._idname!r} has no property {name!r}")
        self._record[name] = value

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in self._names:
            raise AttributeError(f"operator {self._idname!r} has no property {name!r}")
        return self._record.get(name)


class Layout:
    """A recording ``UILayout`` (see the module docstring)."""

    def __init__(self, parent=None, kind="layout", calls=None):
        state = {"enabled": True, "active": True, "alert": False, "operator_context": None,
                 "use_property_split": False, "use_property_decorate": True, "scale_x": 1.0,
                 "scale_y": 1.0}
        object.__setattr__(self, "_state", state)
        object.__setattr__(self, "parent", parent)
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "calls", calls if calls is not None else [])

    # -- attributes
    def __setattr__(self, name, value):
        if name not in _ATTRS:
            raise AttributeError(f"UILayout has no attribute {name!r}")
        self._state[name] = value

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name in _ATTRS:
            return self._state.get(name)
        raise AttributeError(f"UILayout has no attribute {name!r}")

    def _chain(self):
        node = self
        while node is not None:
            yield node
            node = node.parent

    def _effective(self):
        chain = list(self._chain())
        ctx = next((n._state["operator_context"] for n in chain if n._state["operator_context"]),
                   'INVOKE_DEFAULT')
        return (all(bool(n._state["enabled"]) for n in chain),
                all(bool(n._state["active"]) for n in chain),
                any(bool(n._state["alert"]) for n in chain), ctx)

    @staticmethod
    def _check(fn, kwargs):
        unknown = set(kwargs) - _FUNCS[fn]
        if unknown:
            raise TypeError(f"UILayout.{fn}() got unexpected keyword(s) {sorted(unknown)}")
        if "text" in kwargs and not isinstance(kwargs["text"], str):
            raise TypeError(f"UILayout.{fn}(text=...) must be a str, got {type(kwargs['text'])}")

    def _record(self, kind, args, props=None):
        e, a, al, ctx = self._effective()
        c = Call(kind, args, e, a, al, ctx, props if props is not None else {})
        self.calls.append(c)
        return c

    # -- containers
    def _child(self, fn, kwargs):
        self._check(fn, kwargs)
        return Layout(self, fn, self.calls)

    def row(self, **kw):
        return self._child("row", kw)

    def column(self, **kw):
        return self._child("column", kw)

    def box(self, **kw):
        return self._child("box", kw)

    def split(self, **kw):
        return self._child("split", kw)

    def column_flow(self, **kw):
        return self._child("column_flow", kw)

    def grid_flow(self, **kw):
        return self._child("grid_flow", kw)

    # -- items
    def label(self, **kw):
        self._check("label", kw)
        self._record("label", kw)

    def separator(self, **kw):
        self._check("separator", kw)
        self._record("separator", kw)

    def progress(self, **kw):
        self._check("progress", kw)
        f = kw.get("factor", 0.0)
        if not 0.0 <= f <= 1.0:
            raise ValueError(f"progress factor {f} outside 0..1")
        self._record("progress", kw)

    def prop(self, data, property, **kw):
        self._check("prop", kw)
        names = {p.identifier for p in data.bl_rna.properties}
        if property not in names:
            raise AttributeError(f"{type(data).__name__} has no property {property!r}")
        self._record("prop", dict(kw, data=data, property=property))

    def operator(self, operator, **kw):
        self._check("operator", kw)
        props = {}
        op = OperatorProps(operator, props)
        self._record("operator", dict(kw, operator=operator), props)
        return op

    def template_list(self, listtype_name, list_id, dataptr, propname, active_dataptr,
                      active_propname, **kw):
        self._check("template_list", kw)
        for data, name in ((dataptr, propname), (active_dataptr, active_propname)):
            if name not in {p.identifier for p in data.bl_rna.properties}:
                raise AttributeError(f"{type(data).__name__} has no property {name!r}")
        self._record("template_list", dict(kw, listtype_name=listtype_name, propname=propname))

    # -- queries for tests
    def of(self, kind):
        return [c for c in self.calls if c.kind == kind]

    def operators(self, idname=None):
        return [c for c in self.of("operator") if idname is None or c.args["operator"] == idname]

    def reasons(self) -> list[str]:
        """Texts of the alert labels (the disabled buttons' reasons)."""
        return [c.text for c in self.of("label") if c.alert]

    def props(self) -> list[str]:
        return [c.args["property"] for c in self.of("prop")]


def draw_panel(panel_cls, context=None) -> Layout:
    """Call ``panel_cls.draw`` with a recording layout; returns the layout."""
    context = context or bpy.context
    poll = getattr(panel_cls, "poll", None)
    if poll is not None and not poll(context):
        raise AssertionError(f"{panel_cls.__name__}.poll() is False")
    layout = Layout()
    panel_cls.draw(SimpleNamespace(layout=layout, bl_label=panel_cls.bl_label), context)
    return layout
