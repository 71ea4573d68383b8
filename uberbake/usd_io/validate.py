"""Check a stage before baking: USD's own validators plus UberBake's.

``validate_stage`` runs every validator USD knows (``UsdValidation``: composition
errors, stage metadata, UsdGeom/UsdShade/UsdLux rules...) and the project's
validators, which are registered with ``UsdValidation`` as ordinary prim and stage
validators (keyword ``UberBakeValidators``, names ``uberbake:*``), so any tool that
runs all registered validators runs them too once :func:`register_validators` has
been called. They report, for the UberBake schemas:

* an UberLightSet whose ``collection:lights`` resolves to no UsdLux light;
* an UberDoor without ``uberbake:leaf`` targets, or with unauthored or empty
  opening bounds (``openingMin`` not < ``openingMax`` on every axis);
* probe spacings <= 0, ``minSpacing`` > ``maxSpacing``, bad resolutions and bounds;
* thresholds < 0, ``maxDroppedEnergy`` or ``defaultOpening`` outside [0, 1],
  ``texelDensityScale`` <= 0, negative weights, non-finite values;
* tokens outside a schema attribute's ``allowedTokens``;
* UberLightmapAPI / UberLightAPI applied to prims they cannot apply to
  (``ApplyAPI`` does not enforce ``apiSchemaCanOnlyApplyTo``; ``CanApplyAPI`` is
  checked here);
* ``uberbake:`` properties that no schema of the prim defines (typos, or the API
  schema was not applied), a light in several light sets, several settings prims.

Values are checked at the default time and at every authored time sample.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

from uberbake.errors import StageOpenError
from uberbake.usd_io import schema as S

KEYWORD = "UberBakeValidators"
SEVERITIES = ("error", "warning")

LIGHT_SET_CHECKER = "uberbake:LightSetChecker"
DOOR_CHECKER = "uberbake:DoorChecker"
PROBE_VOLUME_CHECKER = "uberbake:ProbeVolumeChecker"
BAKE_SETTINGS_CHECKER = "uberbake:BakeSettingsChecker"
LIGHT_API_CHECKER = "uberbake:LightAPIChecker"
LIGHTMAP_API_CHECKER = "uberbake:LightmapAPIChecker"
NAMESPACE_CHECKER = "uberbake:NamespaceChecker"
STAGE_CHECKER = "uberbake:StageChecker"


@dataclass(frozen=True)
class ValidationIssue:
    """One problem found on a stage.

    severity : 'error' (the bake would be wrong or fail) or 'warning'.
    prim : path of the prim concerned ('/' for the whole stage, '' if unknown).
    message : one sentence, naming the attribute concerned.
    validator : USD's error identifier, '<validator name>.<error name>'
        (e.g. 'uberbake:DoorChecker.NoLeaf', 'usdGeomValidators:StageMetadataChecker.MissingUpAxisMetadata').
    """

    severity: str
    prim: str
    message: str
    validator: str


def has_errors(issues) -> bool:
    """True when any issue has severity 'error'."""
    return any(issue.severity == "error" for issue in issues)


def validate_stage(stage_or_path, *, usd_validators: bool = True) -> list[ValidationIssue]:
    """Validate a stage with USD's validators and UberBake's.

    stage_or_path : a ``Usd.Stage`` or a path (str / os.PathLike) to open.
    usd_validators : also run every validator USD has registered (default True);
        False runs only the UberBake validators.

    Returns the issues sorted by (prim, validator, message); empty when clean.
    Raises StageOpenError (naming the file) when the path is missing or cannot be
    opened as a stage.
    """
    from pxr import Usd, UsdValidation

    stage = _open(stage_or_path) if not isinstance(stage_or_path, Usd.Stage) else stage_or_path
    issues: list[ValidationIssue] = []
    ours = register_validators()
    if not ours:
        issues.append(ValidationIssue(
            "error", "/", "the UberBake schema plugin is not registered (import uberbake before "
            "pxr builds its schema registry); UberBake checks were skipped", "uberbake:Registration"))
    registry = UsdValidation.ValidationRegistry()
    validators = list(registry.GetOrLoadValidatorsByName(ours)) if ours else []
    if usd_validators:
        names = set(ours)
        validators += [v for v in registry.GetOrLoadAllValidators()
                       if v.GetMetadata().name not in names]
    if validators:
        for err in UsdValidation.ValidationContext(validators).Validate(stage):
            issue = _to_issue(err)
            if issue is not None:
                issues.append(issue)
    return sorted(set(issues), key=lambda i: (i.prim, i.validator, i.message, i.severity))


def register_validators() -> list[str]:
    """Register the UberBake validators with UsdValidation once per process.

    Returns their names ([] when the UberBake schema types are unknown, i.e. the
    plugin was registered too late or not at all). Idempotent.
    """
    global _REGISTERED
    if _REGISTERED is not None:
        return list(_REGISTERED)
    from pxr import Usd, UsdValidation

    def type_name(schema_name):
        tf_type = Usd.SchemaRegistry.GetTypeFromSchemaTypeName(schema_name)
        return tf_type.typeName if tf_type and not tf_type.isUnknown else None

    type_names = {n: type_name(n) for n in (S.LIGHT_SET, S.DOOR, S.PROBE_VOLUME, S.BAKE_SETTINGS,
                                            S.LIGHT_API, S.LIGHTMAP_API)}
    if not all(type_names.values()):
        return []  # not cached: a later call in a process that registers the plugin can retry
    registry = UsdValidation.ValidationRegistry()
    prim_validators = [
        (LIGHT_SET_CHECKER, S.LIGHT_SET, _check_light_set,
         "UberLightSet: the collection resolves to at least one UsdLux light; weights, threshold and "
         "dropped-energy bound are in range."),
        (DOOR_CHECKER, S.DOOR, _check_door,
         "UberDoor: leaf targets exist; openingMin < openingMax; defaultOpening in [0,1]; threshold >= 0."),
        (PROBE_VOLUME_CHECKER, S.PROBE_VOLUME, _check_probe_volume,
         "UberProbeVolume: known kind; bounds complete and ordered; spacings > 0 and minSpacing <= "
         "maxSpacing; resolution components 0 or >= 2."),
        (BAKE_SETTINGS_CHECKER, S.BAKE_SETTINGS, _check_bake_settings,
         "UberBakeSettings: known quality and encoding; samples >= 0; maxBounces >= -1; shOrder in "
         "{1,2}; texelsPerUnit >= 0."),
        (LIGHT_API_CHECKER, S.LIGHT_API, _check_light_api,
         "UberLightAPI: applied to a prim it can apply to (UsdLux light or gprim); known direct token."),
        (LIGHTMAP_API_CHECKER, S.LIGHTMAP_API, _check_lightmap_api,
         "UberLightmapAPI: applied to a gprim; known receive token; texelDensityScale > 0; "
         "lightmapUV not empty."),
    ]
    for name, schema_name, fn, doc in prim_validators:
        if not registry.HasValidator(name):
            metadata = UsdValidation.ValidatorMetadata(
                name=name, doc=doc, keywords=[KEYWORD], schemaTypes=[type_names[schema_name]])
            registry.RegisterPrimValidator(metadata, _guarded(name, fn))
    if not registry.HasValidator(NAMESPACE_CHECKER):
        registry.RegisterPrimValidator(UsdValidation.ValidatorMetadata(
            name=NAMESPACE_CHECKER, keywords=[KEYWORD],
            doc="Every authored uberbake: property is defined by one of the prim's schemas."),
            _guarded(NAMESPACE_CHECKER, _check_namespace))
    if not registry.HasValidator(STAGE_CHECKER):
        registry.RegisterStageValidator(UsdValidation.ValidatorMetadata(
            name=STAGE_CHECKER, keywords=[KEYWORD],
            doc="A light belongs to at most one UberLightSet; at most one UberBakeSettings prim."),
            _guarded(STAGE_CHECKER, _check_stage))
    _REGISTERED = [n for n, *_ in prim_validators] + [NAMESPACE_CHECKER, STAGE_CHECKER]
    return list(_REGISTERED)


_REGISTERED: list[str] | None = None


# --------------------------------------------------------------------------- helpers


def _open(path):
    from pxr import Tf, Usd

    name = os.fspath(path)
    if not os.path.isfile(name):
        raise StageOpenError("no such stage file", file=name)
    try:
        stage = Usd.Stage.Open(name)
    except Tf.ErrorException as exc:
        parts = [getattr(a, "commentary", None) or str(a) for a in exc.args] or [str(exc)]
        detail = "; ".join(" ".join(p.split()) for p in parts)
        raise StageOpenError(f"cannot open stage: {detail[:500]}", file=name) from None
    if stage is None:
        raise StageOpenError("cannot open stage", file=name)
    return stage


def _to_issue(err):
    from pxr import UsdValidation

    kind = err.GetType()
    if kind == UsdValidation.ValidationErrorType.Error:
        severity = "error"
    elif kind in (UsdValidation.ValidationErrorType.Warn, UsdValidation.ValidationErrorType.Info):
        severity = "warning"
    else:
        return None
    prim = ""
    for site in err.GetSites():
        if site.IsProperty():
            prim = str(site.GetProperty().GetPrimPath())
        elif site.IsPrim():
            prim = str(site.GetPrim().GetPath())
        elif site.GetPrimSpec():
            prim = str(site.GetPrimSpec().path)
        if prim:
            break
    return ValidationIssue(severity, prim, " ".join(err.GetMessage().split()), err.GetIdentifier())


def _guarded(name, fn):
    """Wrap a check so a Python exception becomes a reported error, not a lost one."""
    from pxr import UsdValidation

    def task(obj, time_range=None):
        try:
            return fn(obj)
        except Exception as exc:  # a bug in a check must not hide the stage's problems
            site_owner = obj if hasattr(obj, "GetStage") else None
            sites = ([UsdValidation.ValidationErrorSite(site_owner.GetStage(), site_owner.GetPath())]
                     if site_owner is not None else [])
            return [UsdValidation.ValidationError(
                "InternalError", UsdValidation.ValidationErrorType.Error, sites,
                f"{name} failed: {type(exc).__name__}: {exc}")]

    return task


class _Report:
    """Collects UsdValidation errors for one prim."""

    def __init__(self, prim):
        self.prim = prim
        self.errors = []

    def add(self, name, message, *, prop=None, warning=False):
        from pxr import UsdValidation

        path = self.prim.GetPath()
        if prop:
            path = path.AppendProperty(prop)
        kind = UsdValidation.ValidationErrorType.Warn if warning else UsdValidation.ValidationErrorType.Error
        self.errors.append(UsdValidation.ValidationError(
            name, kind, [UsdValidation.ValidationErrorSite(self.prim.GetStage(), path)], message))


def _values(prim, name):
    """Values of an attribute at the default time and at each authored time sample."""
    from pxr import Usd

    attr = prim.GetAttribute(name)
    if not attr:
        return []
    values = [attr.Get(Usd.TimeCode.Default())]
    values += [attr.Get(t) for t in attr.GetTimeSamples()]
    return [v for v in values if v is not None]


def _authored(prim, name):
    attr = prim.GetAttribute(name)
    return bool(attr) and attr.HasAuthoredValue()


def _components(value):
    try:
        return [float(c) for c in value]
    except TypeError:
        return [float(value)]


def _check_range(report, prim, name, *, lo=None, hi=None, lo_open=False, what="", error="OutOfRange"):
    """Error when a (scalar or vector) attribute is non-finite or outside [lo, hi] (lo_open: (lo, hi])."""
    for value in _values(prim, name):
        comps = _components(value)
        if not all(math.isfinite(c) for c in comps):
            report.add("NonFinite", f"{name} = {value} is not finite", prop=name)
            return
        bad = [c for c in comps if (lo is not None and (c <= lo if lo_open else c < lo))
               or (hi is not None and c > hi)]
        if bad:
            report.add(error, f"{name} = {value}: must be {what}", prop=name)
            return


def _check_tokens(report, prim, names):
    for name in names:
        attr = prim.GetAttribute(name)
        if not attr:
            continue
        allowed = [str(t) for t in (attr.GetMetadata("allowedTokens") or [])]
        for value in _values(prim, name):
            if allowed and str(value) not in allowed:
                report.add("UnknownToken", f"{name} = {str(value)!r} is not one of {', '.join(allowed)}",
                           prop=name)
                break


def _check_can_apply(report, prim, api_name):
    result = prim.CanApplyAPI(api_name)
    ok = result if isinstance(result, bool) else bool(result[0])
    if not ok:
        report.add("CannotApply", f"{api_name} cannot apply to a prim of type "
                   f"'{prim.GetTypeName() or '(typeless)'}': {api_name} is for "
                   + ("UsdLux lights and gprims" if api_name == S.LIGHT_API else "gprims"))


def _check_bounds(report, prim, min_name, max_name, *, required):
    """Both or neither corner authored (both if required); min < max on every axis."""
    has_min, has_max = _authored(prim, min_name), _authored(prim, max_name)
    if not has_min and not has_max:
        if required:
            report.add("MissingBounds", f"{min_name} and {max_name} are not authored", prop=min_name)
        return
    if has_min != has_max:
        missing = max_name if has_min else min_name
        report.add("MissingBounds", f"{missing} is not authored (its partner is)", prop=missing)
        return
    lo, hi = prim.GetAttribute(min_name).Get(), prim.GetAttribute(max_name).Get()
    lo_c, hi_c = _components(lo), _components(hi)
    if not all(math.isfinite(c) for c in lo_c + hi_c):
        report.add("NonFinite", f"{min_name} / {max_name} are not finite", prop=min_name)
    elif not all(a < b for a, b in zip(lo_c, hi_c)):
        report.add("EmptyBounds", f"{min_name} = {tuple(lo_c)} must be < {max_name} = {tuple(hi_c)} "
                   "on every axis", prop=min_name)


def _light_set_lights(prim):
    """Paths of the UsdLux lights a light set's collection resolves to."""
    from pxr import Usd, UsdLux

    collection = Usd.CollectionAPI(prim, S.LIGHT_SET_COLLECTION)
    query = collection.ComputeMembershipQuery()
    stage = prim.GetStage()
    paths = Usd.CollectionAPI.ComputeIncludedPaths(query, stage)
    return [p for p in paths if stage.GetPrimAtPath(p).HasAPI(UsdLux.LightAPI)]


# --------------------------------------------------------------------------- checks


def _check_light_set(prim):
    from pxr import Usd

    report = _Report(prim)
    if not _light_set_lights(prim):
        report.add("NoLights", f"collection:{S.LIGHT_SET_COLLECTION} resolves to no UsdLux light "
                   f"(author collection:{S.LIGHT_SET_COLLECTION}:includes or :membershipExpression)")
    collection = Usd.CollectionAPI(prim, S.LIGHT_SET_COLLECTION)
    for target in collection.GetIncludesRel().GetForwardedTargets():
        if not prim.GetStage().GetPrimAtPath(target):
            report.add("MissingTarget", f"collection:{S.LIGHT_SET_COLLECTION}:includes target <{target}> "
                       "does not exist", prop=f"collection:{S.LIGHT_SET_COLLECTION}:includes", warning=True)
    _check_range(report, prim, S.LIGHT_SET_DEFAULT_WEIGHT, lo=0.0, what=">= 0 per channel")
    _check_range(report, prim, S.LIGHT_SET_THRESHOLD, lo=0.0, what=">= 0")
    _check_range(report, prim, S.LIGHT_SET_MAX_DROPPED, lo=0.0, hi=1.0, what="in [0, 1]")
    return report.errors


def _check_door(prim):
    report = _Report(prim)
    stage = prim.GetStage()
    rel = prim.GetRelationship(S.DOOR_LEAF)
    targets = rel.GetForwardedTargets() if rel else []
    if not targets:
        report.add("NoLeaf", f"{S.DOOR_LEAF} has no targets: name the gprims of the door leaf",
                   prop=S.DOOR_LEAF)
    for target in targets:
        if not stage.GetPrimAtPath(target):
            report.add("MissingTarget", f"{S.DOOR_LEAF} target <{target}> does not exist", prop=S.DOOR_LEAF)
    _check_bounds(report, prim, S.DOOR_OPENING_MIN, S.DOOR_OPENING_MAX, required=True)
    _check_range(report, prim, S.DOOR_DEFAULT_OPENING, lo=0.0, hi=1.0, what="in [0, 1]")
    _check_range(report, prim, S.DOOR_THRESHOLD, lo=0.0, what=">= 0")
    return report.errors


def _check_probe_volume(prim):
    report = _Report(prim)
    _check_tokens(report, prim, [S.PROBE_KIND])
    kind = str(prim.GetAttribute(S.PROBE_KIND).Get())
    rel = prim.GetRelationship(S.PROBE_TARGETS)
    targets = rel.GetForwardedTargets() if rel else []
    has_bounds = _authored(prim, S.PROBE_BOUNDS_MIN) or _authored(prim, S.PROBE_BOUNDS_MAX)
    _check_bounds(report, prim, S.PROBE_BOUNDS_MIN, S.PROBE_BOUNDS_MAX, required=False)
    if kind == S.PROBE_LOCAL and not targets and not has_bounds:
        report.add("NoExtent", f"a local probe volume needs {S.PROBE_TARGETS} or "
                   f"{S.PROBE_BOUNDS_MIN}/{S.PROBE_BOUNDS_MAX}", prop=S.PROBE_TARGETS)
    if kind == S.PROBE_GLOBAL and targets:
        report.add("IgnoredTargets", f"{S.PROBE_TARGETS} is ignored by a global probe volume",
                   prop=S.PROBE_TARGETS, warning=True)
    for target in targets:
        if not prim.GetStage().GetPrimAtPath(target):
            report.add("MissingTarget", f"{S.PROBE_TARGETS} target <{target}> does not exist",
                       prop=S.PROBE_TARGETS)
    _check_range(report, prim, S.PROBE_SPACING, lo=0.0, lo_open=True, what="> 0", error="BadSpacing")
    _check_range(report, prim, S.PROBE_MIN_SPACING, lo=0.0, lo_open=True, what="> 0", error="BadSpacing")
    _check_range(report, prim, S.PROBE_MAX_SPACING, lo=0.0, lo_open=True, what="> 0", error="BadSpacing")
    lo_attr, hi_attr = prim.GetAttribute(S.PROBE_MIN_SPACING), prim.GetAttribute(S.PROBE_MAX_SPACING)
    lo, hi = lo_attr.Get(), hi_attr.Get()
    if lo is not None and hi is not None and lo > hi:
        report.add("BadSpacing", f"{S.PROBE_MIN_SPACING} = {lo} must be <= {S.PROBE_MAX_SPACING} = {hi}",
                   prop=S.PROBE_MIN_SPACING)
    for value in _values(prim, S.PROBE_RESOLUTION):
        if any(c < 0 or c == 1 for c in value):
            report.add("BadResolution", f"{S.PROBE_RESOLUTION} = {tuple(value)}: each component must be "
                       "0 (use spacing) or >= 2", prop=S.PROBE_RESOLUTION)
            break
    return report.errors


def _check_bake_settings(prim):
    report = _Report(prim)
    _check_tokens(report, prim, [S.SET_QUALITY, S.SET_ENCODING])
    _check_range(report, prim, S.SET_SAMPLES, lo=0, what=">= 0 (0 = preset)")
    _check_range(report, prim, S.SET_MAX_BOUNCES, lo=-1, what=">= -1 (-1 = preset)")
    _check_range(report, prim, S.SET_TEXELS_PER_UNIT, lo=0.0, what=">= 0 (0 = preset)")
    for value in _values(prim, S.SET_SH_ORDER):
        if value not in (1, 2):
            report.add("OutOfRange", f"{S.SET_SH_ORDER} = {value}: must be 1 or 2", prop=S.SET_SH_ORDER)
            break
    return report.errors


def _check_light_api(prim):
    report = _Report(prim)
    _check_can_apply(report, prim, S.LIGHT_API)
    _check_tokens(report, prim, [S.LIGHT_DIRECT])
    return report.errors


def _check_lightmap_api(prim):
    report = _Report(prim)
    _check_can_apply(report, prim, S.LIGHTMAP_API)
    _check_tokens(report, prim, [S.LM_RECEIVE])
    _check_range(report, prim, S.LM_TEXEL_DENSITY_SCALE, lo=0.0, lo_open=True, what="> 0")
    for value in _values(prim, S.LM_UV_PRIMVAR):
        if not str(value):
            report.add("EmptyName", f"{S.LM_UV_PRIMVAR} is empty: name the lightmap UV primvar",
                       prop=S.LM_UV_PRIMVAR)
            break
    return report.errors


def _check_namespace(prim):
    if prim.IsPseudoRoot():
        return []
    report = _Report(prim)
    names = prim.GetAuthoredPropertiesInNamespace(S.NS.rstrip(":"))
    if not names:
        return []
    defined = set(prim.GetPrimDefinition().GetPropertyNames())
    for prop in names:
        name = prop.GetName()
        if name not in defined:
            report.add("UndefinedProperty", f"{name} is not defined by the prim's schemas (a typo, or "
                       f"the API schema that defines it is not applied); it is ignored", prop=name,
                       warning=True)
    return report.errors


def _check_stage(stage):
    from pxr import UsdValidation

    errors = []

    def add(name, path, message):
        errors.append(UsdValidation.ValidationError(
            name, UsdValidation.ValidationErrorType.Warn,
            [UsdValidation.ValidationErrorSite(stage, path)], message))

    sets_of_light: dict = {}
    settings = []
    for prim in stage.Traverse():
        type_name = prim.GetTypeName()
        if type_name == S.LIGHT_SET:
            for light in _light_set_lights(prim):
                sets_of_light.setdefault(light, []).append(str(prim.GetPath()))
        elif type_name == S.BAKE_SETTINGS:
            settings.append(prim.GetPath())
    for light, sets in sorted(sets_of_light.items()):
        if len(sets) > 1:
            add("LightInSeveralSets", light, f"the light is in {len(sets)} light sets ({', '.join(sets)}); "
                "its light would be baked once per set")
    if len(settings) > 1:
        add("SeveralSettings", settings[1], f"{len(settings)} UberBakeSettings prims; only the first, "
            f"<{settings[0]}>, is used")
    return errors
