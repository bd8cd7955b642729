"""The service layer for communities: create, read, list, change (with their history), archive,
and the enrollment key agents register with.

Functions take a Session and the caller's :class:`~service.domain.auth.Principal`, check
authorization, validate against the solver's rules, write through the repository (flush
only) and return response schemas.  The caller's unit of work commits.  A community's agents
are :mod:`service.domain.agents`, their uploads :mod:`service.domain.uploads`.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy.orm import Session

import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.enums import ShapingMethod
from microclear_client.models import (
    CommunityChangeRead,
    CommunityCreate,
    CommunityCreated,
    CommunityRead,
    CommunityUpdate,
    EnrollmentKeyIssued,
    ShapingCapRead,
)
from service.config import Settings
from service.domain.auth import Principal, hash_token, new_token, require_admin, require_member
from service.domain.inputs import cap_is_stale, iso_utc, lookahead_intervals
from service.problems import ProblemError, limit_exceeded, not_found
from service.store.models import Community, utcnow


def community_read(session: Session, c: Community) -> CommunityRead:
    cap = None
    if c.cap_method is not None:  # delta_max None: the grid bounds every price, no cap is needed
        record = None if c.cap_fingerprint is None else repo.shaping_record_for(session, c.id, c.cap_fingerprint)
        outcome = {} if record is None else record.result
        window = outcome.get("window_start")
        cap = ShapingCapRead(
            delta_max=c.cap_delta_max,
            needed=c.cap_delta_max is not None,
            reason=None if c.cap_delta_max is not None else outcome.get("reason"),
            method=ShapingMethod(c.cap_method),
            computed_at=c.cap_updated_at,
            stale=cap_is_stale(session, c),
            window_start=None if window is None else datetime.fromisoformat(window.replace("Z", "+00:00")),
            fingerprint=c.cap_fingerprint or "",
        )
    columns = (
        "id",
        "name",
        "horizon",
        "price_threshold",
        "interval_minutes",
        "timezone",
        "currency",
        "missing_data",
        "max_state_age",
        "lookahead",
        "settle_after",
        "terminal",
        "feeder_alert_share",
        "max_state_deviation",
        "surplus",
        "imbalance_price",
        "grid",
        "created_at",
        "archived_at",
    )
    return CommunityRead(
        **{k: getattr(c, k) for k in columns},
        resolution=timegrid.format_resolution(timedelta(minutes=c.interval_minutes)),
        start=c.start_at,
        agent_count=repo.count_agents(session, c.id),
        shaping_cap=cap,
    )


#: the imbalance prices that refer to the grid's tariff (side → name)
_GRID_PRICES = {"shortfall": "import_price", "surplus": "export_price"}


def check_imbalance(imbalance: dict[str, Any] | None, *, has_grid: bool) -> None:
    """422 when an imbalance price refers to the grid's tariff (π_t, ρ_t) and the community has (or
    would have) no grid connection."""
    for side, name in _GRID_PRICES.items():
        if imbalance is not None and imbalance[side] == name and not has_grid:
            raise ProblemError(
                422,
                "validation",
                f"imbalance_price.{side} = {name!r} needs a grid connection, and the community would have none; "
                "give a price in currency/kWh or 'price' (the firm price), or keep the grid connection",
                field=f"imbalance_price.{side}",
                rule="needs-grid",
            )


def create_community(
    session: Session, p: Principal, body: CommunityCreate, *, limits: Settings | None = None
) -> CommunityCreated:
    require_admin(p)
    if limits is not None and body.horizon > limits.max_horizon:
        raise limit_exceeded("max_horizon", body.horizon, limits.max_horizon, "horizon", field="horizon")
    imbalance = None if body.imbalance_price is None else body.imbalance_price.model_dump()
    grid = None if body.grid is None else body.grid.model_dump()
    check_imbalance(imbalance, has_grid=grid is not None)
    _community_name_free(session, body.name)
    lookahead_intervals(body.lookahead, body.minutes)
    if body.start is not None:
        start = body.start.astimezone(UTC)
    else:  # the next interval boundary after now, on the grid through the current hour
        now = utcnow()
        hour = now.replace(minute=0, second=0, microsecond=0)
        start = timegrid.next_boundary(now, hour, timedelta(minutes=body.minutes))
    key = new_token()
    c = repo.add_community(
        session,
        Community(
            name=body.name,
            horizon=body.horizon,
            price_threshold=body.price_threshold,
            interval_minutes=body.minutes,
            start_at=start,
            timezone=body.timezone,
            currency=body.currency,
            missing_data=body.missing_data,
            max_state_age=body.max_state_age,
            lookahead=body.lookahead,
            settle_after=body.settle_after,
            terminal=body.terminal,
            feeder_alert_share=body.feeder_alert_share,
            max_state_deviation=body.max_state_deviation,
            surplus=body.surplus,
            imbalance_price=imbalance,
            grid=grid,
            enrollment_key_hash=hash_token(key),
        ),
    )
    return CommunityCreated(**community_read(session, c).model_dump(), enrollment_key=key)


def update_community(
    session: Session, p: Principal, community_id: int, body: CommunityUpdate, *, limits: Settings | None = None
) -> CommunityRead:
    """Change λ†, the default window, the name, the time zone, the missing-data policy or the
    imbalance prices (admin); each change is kept in the community's history and applies to the
    next clearing or statement (a new λ† makes the cap stale)."""
    require_admin(p)
    c = active_community_or_404(session, community_id)
    changes = body.model_dump(exclude_unset=True)
    if "horizon" in changes and limits is not None and changes["horizon"] > limits.max_horizon:
        raise limit_exceeded("max_horizon", changes["horizon"], limits.max_horizon, "horizon", field="horizon")
    if "imbalance_price" in changes or "grid" in changes:
        grid = changes.get("grid", c.grid)
        check_imbalance(changes.get("imbalance_price", c.imbalance_price), has_grid=grid is not None)
    if "name" in changes:
        _community_name_free(session, changes["name"], exclude_id=c.id)
    if changes.get("lookahead") is not None:
        lookahead_intervals(changes["lookahead"], c.interval_minutes)
    changed = False
    for field, new in changes.items():
        old = getattr(c, field)
        if old != new:
            repo.add_change(session, c.id, field=field, old=old, new=new, by=p.label)
            setattr(c, field, new)
            changed = True
    repo.flush(session)
    if changed:  # λ†, the window, the grid, the missing-data rule: what δ_max depends on (a name too, harmlessly)
        repo.touch_inputs(session, c.id)
    return community_read(session, c)


def community_history(session: Session, p: Principal, community_id: int) -> list[CommunityChangeRead]:
    """Every change of the community's settings, oldest first (admin)."""
    require_admin(p)
    community_or_404(session, community_id)
    return [CommunityChangeRead.model_validate(ch) for ch in repo.list_changes(session, community_id)]


def community_or_404(session: Session, community_id: int) -> Community:
    """The community, or 404 ``not-found``."""
    c = repo.get_community(session, community_id)
    if c is None:
        raise not_found("community", community_id)
    return c


def require_active(c: Community) -> None:
    """409 ``conflict`` when the community is archived: its data is kept, nothing new happens."""
    if c.archived_at is not None:
        raise ProblemError(
            409,
            "conflict",
            f"community {c.id} ('{c.name}') was archived at {iso_utc(c.archived_at)}: its data is kept and can be "
            "read, but it is not cleared, changed or joined any more",
            rule="archived",
        )


def active_community_or_404(session: Session, community_id: int) -> Community:
    """The community, or 404; 409 when it is archived."""
    c = community_or_404(session, community_id)
    require_active(c)
    return c


def archive_community(session: Session, p: Principal, community_id: int) -> CommunityRead:
    """Archive a community (admin): its data is kept; its enrollment key and every agent's token
    are revoked, its schedules paused, and it is cleared, changed or joined no more (409)."""
    require_admin(p)
    c = active_community_or_404(session, community_id)
    now = utcnow()
    c.archived_at = now
    c.enrollment_key_hash = hash_token(new_token())  # a key nobody holds
    for a in repo.list_agents(session, c.id):
        a.token_hash = hash_token(new_token())
    repo.pause_schedules(session, c.id)
    repo.add_change(session, c.id, field="archived_at", old=None, new=iso_utc(now), by=p.label)
    repo.flush(session)
    return community_read(session, c)


def get_community(session: Session, p: Principal, community_id: int) -> CommunityRead:
    require_member(p, community_id)
    return community_read(session, community_or_404(session, community_id))


def list_communities(
    session: Session, p: Principal, *, limit: int | None = None, after: int | None = None
) -> list[CommunityRead]:
    """Communities by id: at most ``limit``, those with an id above ``after``."""
    require_admin(p)
    return [community_read(session, c) for c in repo.list_communities(session, limit=limit, after=after)]


def _community_name_free(session: Session, name: str, exclude_id: int | None = None) -> None:
    """409 naming the field when another community has this name (names are unique: migration 0010)."""
    if repo.community_name_taken(session, name, exclude_id=exclude_id):
        raise ProblemError(
            409, "conflict", f"a community named '{name}' already exists; names are unique", field="name", rule="unique"
        )


def rotate_enrollment_key(session: Session, p: Principal, community_id: int) -> EnrollmentKeyIssued:
    """A new enrollment key for a community (admin): the previous one stops working at once;
    agents already registered keep their tokens."""
    require_admin(p)
    c = community_or_404(session, community_id)
    key = new_token()
    c.enrollment_key_hash = hash_token(key)
    session.flush()
    return EnrollmentKeyIssued(community_id=c.id, enrollment_key=key)
