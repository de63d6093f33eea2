"""ROS parameter glue: the sections of :data:`ulel_session.config.SCHEMA` as node parameters.

A node declares the sections it uses (:data:`~ulel_session.config.NODE_SECTIONS`) with
:class:`NodeConfig`; every ``section.key`` becomes a ROS parameter of that name with a
:class:`~rcl_interfaces.msg.ParameterDescriptor` built from its :class:`Setting`:
description, type from the default (DOUBLE, INTEGER, STRING, BOOL, DOUBLE_ARRAY), a
``FloatingPointRange`` (step 0) or ``IntegerRange`` from ``lo``/``hi`` for scalars, the
choices in ``additional_constraints``, and ``read_only``.

Values come from ``--ros-args --params-file F`` (several files, later ones override earlier
ones), ``-p section.key:=value`` or ``parameter_overrides=``; the node's config is then
``defaults()`` merged with the node's parameter values and :func:`validate`-d, which is
exactly what :func:`~ulel_session.factory.load_config` gives for the same files (for the
sections the node declares). Two YAML spellings rcl parses differently from PyYAML are
normalised before declaring: an integer where the schema has a float (``mass_kg: 70``) and
an empty list (``q0: []``, which rcl reads as "not set").

Changes at run time go through an on-set callback that runs the same checks
(:func:`merge_params` then :func:`validate` on a copy) and refuses with
``SetParametersResult(successful=False, reason='section.key: why')``. Accepted changes are
merged into :attr:`NodeConfig.cfg` and reported to the node's ``on_change`` callback.

Node options that are not part of a session's config (e.g. ``expect_recorder``,
``bridge.*``, ``rt.*``) are declared with :meth:`NodeConfig.local` from their Setting in
:data:`~ulel_session.config.NODE_OPTIONS` (nothing is declared outside the schema).

Limits only tighten at run time: a change of a key in
:data:`~ulel_session.config.RUNTIME_RULES` (schema keys and node-local options alike) is
refused unless it moves in that key's safer direction
(:func:`~ulel_session.config.runtime_violation`); a node adds its own cross-checks against
its live state with :meth:`NodeConfig.add_check` (e.g. the controller: the gains in use must
stay inside new gain bounds). Everything is decided in the on-set callback, before the value
is stored: nothing is accepted first and refused after.
"""
from __future__ import annotations

import copy
import math

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.parameter import Parameter

from . import config as C
from . import factory

_TYPE_OF = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
            float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING,
            list: ParameterType.PARAMETER_DOUBLE_ARRAY}

_PTYPE = {ParameterType.PARAMETER_BOOL: Parameter.Type.BOOL,
          ParameterType.PARAMETER_INTEGER: Parameter.Type.INTEGER,
          ParameterType.PARAMETER_DOUBLE: Parameter.Type.DOUBLE,
          ParameterType.PARAMETER_STRING: Parameter.Type.STRING,
          ParameterType.PARAMETER_DOUBLE_ARRAY: Parameter.Type.DOUBLE_ARRAY,
          ParameterType.PARAMETER_STRING_ARRAY: Parameter.Type.STRING_ARRAY,
          ParameterType.PARAMETER_INTEGER_ARRAY: Parameter.Type.INTEGER_ARRAY}


def param_type(default) -> int:
    """ROS parameter type (``ParameterType`` constant) of a schema default."""
    return _TYPE_OF[type(default)]


def descriptor(name: str, s: C.Setting) -> ParameterDescriptor:
    """The descriptor of schema setting ``s`` named ``name`` (``section.key``)."""
    typ = param_type(s.default)
    d = ParameterDescriptor(name=name, type=typ, description=s.description,
                            read_only=bool(s.read_only))
    if typ == ParameterType.PARAMETER_DOUBLE and (s.lo is not None or s.hi is not None):
        lo = -1.7976931348623157e308 if s.lo is None else float(s.lo)
        hi = 1.7976931348623157e308 if s.hi is None else float(s.hi)
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    elif typ == ParameterType.PARAMETER_INTEGER and (s.lo is not None or s.hi is not None):
        lo = -(2**63) if s.lo is None else int(s.lo)
        hi = 2**63 - 1 if s.hi is None else int(s.hi)
        d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
    constraints = []
    if typ == ParameterType.PARAMETER_DOUBLE_ARRAY and (s.lo is not None or s.hi is not None):
        constraints.append(f'each element in [{s.lo:g}, {s.hi:g}]')
    if s.choices:
        constraints.append('one of: ' + ', '.join(s.choices))
    d.additional_constraints = '; '.join(constraints)
    return d


def ros_value_to_cfg(value):
    """A parameter value as the config module expects it (arrays as lists)."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)) or type(value).__name__ == 'array':
        return [float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                for v in value]
    return value


def _coerce_override(p: Parameter, typ: int):
    """Normalise an override rcl parsed differently from PyYAML; ``None`` = leave it."""
    want = _PTYPE[typ]
    if p.type_ == want:
        return None
    v = p.value
    if typ == ParameterType.PARAMETER_DOUBLE and p.type_ == Parameter.Type.INTEGER:
        return Parameter(p.name, Parameter.Type.DOUBLE, float(v))
    if typ == ParameterType.PARAMETER_DOUBLE_ARRAY:
        if p.type_ == Parameter.Type.NOT_SET or (p.type_ in (Parameter.Type.BYTE_ARRAY,
                                                             Parameter.Type.INTEGER_ARRAY,
                                                             Parameter.Type.BOOL_ARRAY)
                                                 and len(v) == 0):
            return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [])
        if p.type_ == Parameter.Type.INTEGER_ARRAY:
            return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(x) for x in v])
    return None


def _reason(name: str, exc: Exception) -> str:
    msg = str(exc)
    # config errors may carry a "where: " prefix; keep the part that names the key
    if name in msg:
        return msg[msg.index(name):]
    return f'{name}: {msg}'


def declare_option(node, name: str, options_of: str | None = None):
    """Declare node option ``name`` of ``options_of`` (default: the node's name) from its
    Setting in :data:`~ulel_session.config.NODE_OPTIONS`; its value. Out-of-range values
    are refused by rclpy (the descriptor's range), a bad choice here (ConfigError naming
    the option). Used alone by the nodes without session sections (recorder, live view:
    no callbacks, no reference cycle) and by :meth:`NodeConfig.local`."""
    who = options_of or node.get_name()
    opts = C.NODE_OPTIONS.get(who, {})
    if name not in opts:
        raise C.ConfigError(f'{name}: not an option of {who} in config.NODE_OPTIONS '
                            f'(declare it there)')
    s = opts[name]
    read_only, description = bool(s.read_only), s.description
    rule = C.RUNTIME_RULES.get(name)
    if rule is not None:
        read_only = read_only or rule[0] == 'fixed'
        description = f'{description} [run time: {rule[0]} only]' \
            if not read_only else description
    default = list(s.default) if isinstance(s.default, list) else s.default
    if isinstance(default, list) and default and isinstance(default[0], str):
        desc = ParameterDescriptor(name=name, description=description,
                                   type=ParameterType.PARAMETER_STRING_ARRAY,
                                   read_only=read_only)
    else:
        desc = descriptor(name, C.Setting(default, description, s.lo, s.hi, read_only,
                                          s.choices))
        overrides = getattr(node, '_parameter_overrides', None)
        if overrides is not None and name in overrides:
            fixed = _coerce_override(overrides[name], param_type(default))
            if fixed is not None:
                overrides[name] = fixed
    v = node.declare_parameter(name, default, desc).value
    v = list(v) if isinstance(v, (list, tuple)) or type(v).__name__ == 'array' else v
    C.check_option(name, v, who)          # choices (ranges: rclpy did)
    return v


class NodeConfig:
    """The config sections of one node as ROS parameters (see the module docstring).

    Parameters
    ----------
    node : rclpy.node.Node
    sections : iterable of str
        Sections to declare; default: ``NODE_SECTIONS[node.get_name()]``.
    on_change : callable(cfg, names), optional
        Called after an accepted change with the new config and the changed names.
    """

    def __init__(self, node, sections=None, on_change=None, options_of: str | None = None):
        self.node = node
        #: whose :data:`~ulel_session.config.NODE_OPTIONS` :meth:`local` declares
        self.options_of = options_of or node.get_name()
        self.sections = tuple(sections if sections is not None
                              else C.NODE_SECTIONS[node.get_name()])
        self.on_change = on_change
        self.names: dict[str, tuple[str, str]] = {}
        self.local_names: set[str] = set()
        self._declared_locals: set[str] = set()     # changes of these reach on_change
        self.checks = []
        overrides = getattr(node, '_parameter_overrides', None)
        for sec in self.sections:
            for key, s in C.SCHEMA[sec].items():
                name = f'{sec}.{key}'
                typ = param_type(s.default)
                if overrides is not None and name in overrides:
                    fixed = _coerce_override(overrides[name], typ)
                    if fixed is not None:
                        overrides[name] = fixed
                desc = descriptor(name, s)
                if typ == ParameterType.PARAMETER_DOUBLE_ARRAY:
                    self._declare_array(name, [float(x) for x in s.default], desc, overrides)
                else:
                    node.declare_parameter(name, s.default, desc)
                self.names[name] = (sec, key)
        self.cfg = self._build()
        node.add_pre_set_parameters_callback(self._pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)

    def _declare_array(self, name, default, desc, overrides):
        """A DOUBLE_ARRAY parameter. rclpy infers an empty list as BYTE_ARRAY, so a
        parameter whose default or given value is empty (``plant.q0: []``) is declared
        with dynamic typing; the config checks then enforce "a list of numbers"."""
        ov = overrides.get(name) if overrides is not None else None
        empty_ov = ov is not None and (ov.type_ == Parameter.Type.NOT_SET or (
            isinstance(ov.value, (list, tuple)) or type(ov.value).__name__ == 'array')
            and len(ov.value) == 0)
        if not default or empty_ov:
            if empty_ov:
                overrides[name] = Parameter(name, value=[])
            desc.dynamic_typing = True
            self.node.declare_parameter(name, [], desc)
        else:
            self.node.declare_parameter(name, default, desc)

    # ------------------------------------------------------------------ config

    def values(self) -> dict:
        """``{'section.key': value}`` of every declared schema parameter."""
        out = {}
        for name in self.names:
            out[name] = ros_value_to_cfg(self.node.get_parameter(name).value)
        return out

    def _build(self) -> dict:
        cfg = C.defaults()
        vals = self.values()
        try:
            C.merge_params(cfg, vals, where=f'{self.node.get_name()}: ')
            factory.validate(cfg)
        except C.ConfigError as exc:
            raise C.ConfigError(f'{self.node.get_name()}: {exc}') from None
        return cfg

    def local(self, name: str):
        """Declare node option ``name`` of :data:`~ulel_session.config.NODE_OPTIONS` (its
        Setting for this node: default, description, range, choices, read-only); returns
        its value. The Setting is the only source (the signature takes nothing else). An option with a
        'down'/'up' entry in :data:`~ulel_session.config.RUNTIME_RULES` that is not
        read-only (the node applies it in ``on_change``, which gets the option's name)
        changes in its safer direction only.
        """
        self.local_names.add(name)
        v = declare_option(self.node, name, self.options_of)
        self._declared_locals.add(name)
        return v

    # ------------------------------------------------------------------ callbacks

    def check(self, params) -> tuple[bool, str]:
        """Would setting ``params`` (list of Parameter) give a valid config?"""
        trial = copy.deepcopy(self.cfg)
        for p in params:
            if p.name in self.local_names:
                try:
                    C.check_option(p.name, ros_value_to_cfg(p.value), self.options_of)
                except C.ConfigError as exc:
                    return False, str(exc)
                if not self.node.has_parameter(p.name):
                    continue                 # being declared: its start value
                old = ros_value_to_cfg(self.node.get_parameter(p.name).value)
                why = C.runtime_violation(p.name, old, ros_value_to_cfg(p.value))
                if why is not None:
                    return False, why
                continue
            if p.name not in self.names:
                return False, f'{p.name}: not a parameter of {self.node.get_name()}'
            if p.type_ == Parameter.Type.NOT_SET:
                return False, f'{p.name}: cannot be unset'
            value = ros_value_to_cfg(p.value)
            sec, key = self.names[p.name]
            if isinstance(C.SCHEMA[sec][key].default, float) and isinstance(value, float) \
                    and not math.isfinite(value):
                return False, f'{p.name}: must be finite, got {value!r}'
            try:
                C.merge_params(trial, {p.name: value})
            except C.ConfigError as exc:
                return False, _reason(p.name, exc)
            why = C.runtime_violation(p.name, self.cfg[sec][key], trial[sec][key])
            if why is not None:
                return False, why
        names = [p.name for p in params]
        try:
            factory.validate(trial)
        except C.ConfigError as exc:
            msg = str(exc)
            if not any(n in msg for n in names):
                msg = f'{", ".join(names)}: {msg}'
            return False, msg
        for fn in self.checks:
            why = fn(trial, names)
            if why is not None:
                return False, why
        return True, ''

    def add_check(self, fn):
        """Add a run-time check ``fn(trial_cfg, names) -> None | 'name: why'`` of the node
        (called after the schema, rule and cross-field checks, before anything is set)."""
        self.checks.append(fn)

    def _pre_set(self, params):
        """Integers given for float settings become floats (as in the YAML files); an
        empty list keeps the list type (so the config check can say what is wrong)."""
        out = []
        for p in params:
            if p.name in self.names:
                sec, key = self.names[p.name]
                fixed = _coerce_override(p, param_type(C.SCHEMA[sec][key].default))
                if fixed is not None:
                    p = fixed
            out.append(p)
        return out

    def _on_set(self, params):
        ok, reason = self.check(params)
        return SetParametersResult(successful=ok, reason=reason)

    def _on_post_set(self, params):
        changed = []
        for p in params:
            if p.name in self.names:
                C.merge_params(self.cfg, {p.name: ros_value_to_cfg(p.value)})
                changed.append(p.name)
            elif p.name in self._declared_locals:
                changed.append(p.name)
        if changed and self.on_change is not None:
            self.on_change(self.cfg, changed)
