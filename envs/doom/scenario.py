"""The modified "defend the line" scenario (paper Sec. VI-A.2), generated from text.

Everything the engine needs is written by this module from a `Scenario` of settings: a WAD with the lumps
DECORATE (player class, ammo, pickups, monsters), MAPINFO, MAP01 / TEXTMAP (UDMF, zdoom namespace) / ENDMAP,
and the ViZDoom .cfg. No ACS, no binary map tools: the engine builds BSP nodes itself for a UDMF map
without ZNODES, monsters replace themselves from their Death states, items respawn through the engine's
`sv_itemrespawn`, and the acid is UDMF sector damage.

Exact pickup counts (ARCHITECTURE.md, Measured facts): every clip or medkit pickup also gives one unit of a "tally" ammo type
used by a dummy weapon in slot 8 (clips) or 9 (medkits), so ViZDoom's AMMO8 / AMMO9 game variables count
pickups exactly; kills are the engine's KILLCOUNT.

Map layout, x to the east, y to the north (map units; the player is 32 wide):

    x = 0 .. corridor_width                       the agent's corridor, acid floor, items at both ends
    x = corridor_width .. + gap                   open floor nobody can enter (blocking lines)
    x = .. + monster_corridor_width               the monsters' corridor

Both corridors run from y = 0 to y = corridor_length; the agent starts in the middle facing east.
"""

from __future__ import annotations

import hashlib
import os
import struct
from dataclasses import dataclass, fields
from pathlib import Path

CLIP_TALLY_SLOT = 8  # AMMO8 counts clip pickups
MEDKIT_TALLY_SLOT = 9  # AMMO9 counts medkit pickups
PISTOL_SLOT = 0  # AMMO0 is the agent's ammo (slot 0 is empty in DoomPlayer; slot 2 keeps its Pistol first)
# Editor numbers of the actors placed on the map (DoomEdNums in the user range).
DOOMEDNUM = {"OprlClip": 20001, "OprlMedkit": 20002, "OprlMonsterSpawner": 20003}


@dataclass(frozen=True)
class Scenario:
    """Settings of the scenario; every default is the paper's rule (Sec. VI-A.2) or our stated choice."""

    start_health: int = 20
    """Health at spawn (paper: 20)."""
    max_health: int = 40
    """Most health held; a medkit is not taken at this health (paper: 40)."""
    medkit_health: int = 15
    """Health a medkit gives, capped at `max_health` (paper: 15)."""
    start_ammo: int = 5
    """Ammo at spawn (paper: 5)."""
    max_ammo: int = 5
    """Most ammo held; a clip is not taken at this ammo (paper: 5)."""
    clip_ammo: int = 5
    """Ammo a clip gives, capped at `max_ammo` (paper: 5)."""
    monsters: int = 3
    """Monsters alive at any time; each dead one is replaced (paper: three)."""
    monster_health: int = 1
    """Monster health: 1 means a single pistol hit kills (paper: "killed after a single shot")."""
    monster_respawn_tics: int = 70
    """Game tics (35 per second) between a monster's death and its replacement at a new random point."""
    item_respawn_tics: int = 175
    """Game tics between an item's pickup and its reappearance at the same spot."""
    acid_damage: int = 1
    """Health the acid floor of the agent's corridor takes per hit."""
    acid_interval: int = 32
    """Game tics between two acid hits."""
    corridor_length: int = 1024
    """Length (map units) of both corridors, north to south."""
    corridor_width: int = 128
    """Width of the agent's corridor; the clip and the medkit of one end lie side by side."""
    gap: int = 256
    """Open floor between the two corridors."""
    monster_corridor_width: int = 64
    """Width of the monsters' corridor."""
    monster_damage_percent: int = 50
    """Percent of the monsters' fireball damage the agent takes (our choice, the paper does not say: at full
    damage the scripted reference agent died within ~160-720 steps in every episode). The acid is exempt."""
    skill: int = 3
    """Doom skill level 1-5 (ViZDoom's default 3). Skill 1 would halve ALL damage, acid included, with the
    engine's rounding; `monster_damage_percent` is used instead. Ammo ignores the skill's ammo rules."""
    episode_steps: int = 1000
    """Agent steps per episode before truncation (the paper's "1000 frames", at `frame_skip`)."""
    frame_skip: int = 4
    """Game tics per agent step; the action repeats over them (Appendix C-B: 4)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"scenario.{f.name} must be an integer, got {value!r}")
            low = (
                0
                if f.name in ("acid_damage", "monster_respawn_tics", "start_ammo", "monsters", "monster_damage_percent")
                else 1
            )
            if value < low:
                raise ValueError(f"scenario.{f.name} must be >= {low}, got {value}")
        if not 1 <= self.skill <= 5:
            raise ValueError(f"scenario.skill must be in 1..5, got {self.skill}")
        if self.start_health > self.max_health or self.start_ammo > self.max_ammo:
            raise ValueError("scenario.start_health/start_ammo must not exceed max_health/max_ammo")
        if self.corridor_width < 48 or self.monster_corridor_width < 48:
            raise ValueError("corridor widths must be >= 48 map units (a player or monster is 32-40 wide)")
        if self.corridor_length < 256:
            raise ValueError(f"scenario.corridor_length must be >= 256, got {self.corridor_length}")

    # -- geometry the env, the scripted agent and the tests share --------------------------------------
    @property
    def monster_x(self) -> float:
        """x of the monsters' corridor centre line."""
        return self.corridor_width + self.gap + self.monster_corridor_width / 2

    @property
    def monster_y_range(self) -> tuple[float, float]:
        """Range of the random y at which monsters spawn (kept 32 units clear of the corridor ends)."""
        return 32.0, float(self.corridor_length - 32)

    @property
    def item_spots(self) -> dict[str, list[tuple[float, float]]]:
        """Where clips and medkits lie: one of each at each end of the agent's corridor, side by side."""
        w, length = self.corridor_width, self.corridor_length
        return {
            "clip": [(24.0, 24.0), (24.0, length - 24.0)],
            "medkit": [(w - 24.0, 24.0), (w - 24.0, length - 24.0)],
        }

    @property
    def player_start(self) -> tuple[float, float]:
        return self.corridor_width / 2, self.corridor_length / 2

    @property
    def episode_tics(self) -> int:
        return self.episode_steps * self.frame_skip


# -- DECORATE ------------------------------------------------------------------------------------------
def decorate(s: Scenario) -> str:
    """Actors: the player class, its ammo and tallies, the pickups and the self-replacing monsters."""
    y0, y1 = s.monster_y_range
    # A successor appears at an absolute point: offsets relative to the dying monster, not rotated
    # (SXF_ABSOLUTEPOSITION); NOCHECKPOSITION so it always appears (THRUACTORS lets overlapping ones part).
    spawn_successor = (
        f'A_SpawnItemEx("OprlMonster", {s.monster_x:.1f} - x, frandom({y0:.1f}, {y1:.1f}) - y, 0, 0, 0, 0, '
        "180, SXF_ABSOLUTEPOSITION | SXF_ABSOLUTEANGLE | SXF_NOCHECKPOSITION)"
    )
    return f"""\
// Generated by envs/doom/scenario.py; do not edit.
ACTOR OprlAmmo : Ammo
{{
  Inventory.Amount {s.clip_ammo}
  Inventory.MaxAmount {s.max_ammo}
  Ammo.BackpackMaxAmount {s.max_ammo}
  Inventory.Icon "CLIPA0"
  +IGNORESKILL
}}

ACTOR OprlClipTally : Ammo
{{
  Inventory.MaxAmount 999999
  +IGNORESKILL
}}

ACTOR OprlMedkitTally : Ammo
{{
  Inventory.MaxAmount 999999
  +IGNORESKILL
}}

ACTOR OprlPistol : Pistol
{{
  Weapon.SlotNumber {PISTOL_SLOT}
  Weapon.AmmoType "OprlAmmo"
  Weapon.AmmoGive 0
  Weapon.AmmoUse 1
  Weapon.SelectionOrder 100
}}

// Dummy weapons whose ammo counts pickups; an AmmoUse nobody reaches keeps them from being selected.
ACTOR OprlClipTallyWeapon : Weapon
{{
  Weapon.SlotNumber {CLIP_TALLY_SLOT}
  Weapon.AmmoType "OprlClipTally"
  Weapon.AmmoUse 1000000
  Weapon.SelectionOrder 9000
  +WEAPON.CHEATNOTWEAPON
  States
  {{
  Ready:
    TNT1 A 1 A_WeaponReady
    Loop
  Deselect:
    TNT1 A 1 A_Lower
    Loop
  Select:
    TNT1 A 1 A_Raise
    Loop
  Fire:
    TNT1 A 1
    Goto Ready
  }}
}}

ACTOR OprlMedkitTallyWeapon : OprlClipTallyWeapon
{{
  Weapon.SlotNumber {MEDKIT_TALLY_SLOT}
  Weapon.AmmoType "OprlMedkitTally"
}}

ACTOR OprlPlayer : DoomPlayer
{{
  Health {s.start_health}
  Player.MaxHealth {s.max_health}
  Player.DisplayName "OprlPlayer"
  // untyped damage (fireballs) is scaled; the acid's own type must be listed, or it inherits "Normal"
  DamageFactor "Normal", {s.monster_damage_percent / 100:.2f}
  DamageFactor "Acid", 1.0
  // the class's slots decide what ViZDoom's AMMOn reports (they override Weapon.SlotNumber)
  Player.WeaponSlot {PISTOL_SLOT}, "OprlPistol"
  Player.WeaponSlot {CLIP_TALLY_SLOT}, "OprlClipTallyWeapon"
  Player.WeaponSlot {MEDKIT_TALLY_SLOT}, "OprlMedkitTallyWeapon"
  Player.StartItem "OprlPistol"
  Player.StartItem "OprlAmmo", {s.start_ammo}
  Player.StartItem "OprlClipTallyWeapon"
  Player.StartItem "OprlMedkitTallyWeapon"
  Player.StartItem "OprlClipTally", 0
  Player.StartItem "OprlMedkitTally", 0
  Player.StartItem "OprlAcidGrace"
}}

// The acid's first hit would land on tic 0 (damage applies when the level time is a multiple of the
// interval): a two-tic radiation suit makes the start really {s.start_health} health.
ACTOR OprlAcidGrace : PowerIronFeet
{{
  Powerup.Duration 2
  Powerup.Color None
}}

// A clip is refused at full ammo (the pickup state fails), otherwise it gives ammo and one tally.
ACTOR OprlClip : CustomInventory {DOOMEDNUM["OprlClip"]}
{{
  Inventory.PickupMessage ""
  Inventory.RespawnTics {s.item_respawn_tics}
  States
  {{
  Spawn:
    CLIP A -1
    Stop
  Pickup:
    TNT1 A 0 A_JumpIfInventory("OprlAmmo", 0, "Refuse")
    TNT1 A 0 A_GiveInventory("OprlAmmo", {s.clip_ammo})
    TNT1 A 0 A_GiveInventory("OprlClipTally", 1)
    Stop
  Refuse:
    TNT1 A 0
    Fail
  }}
}}

ACTOR OprlMedkit : CustomInventory {DOOMEDNUM["OprlMedkit"]}
{{
  Inventory.PickupMessage ""
  Inventory.RespawnTics {s.item_respawn_tics}
  States
  {{
  Spawn:
    MEDI A -1
    Stop
  Pickup:
    TNT1 A 0 A_JumpIfHealthLower({s.max_health}, "Take")
    Fail
  Take:
    TNT1 A 0 A_GiveInventory("Health", {s.medkit_health})
    TNT1 A 0 A_GiveInventory("OprlMedkitTally", 1)
    Stop
  }}
}}

// An alive monster is exactly an "OprlMonster" object: on death it turns at once into a corpse actor that
// plays the death frames, waits, spawns the successor at a new random point and vanishes.
ACTOR OprlMonster : DoomImp
{{
  Health {s.monster_health}
  +THRUACTORS
  DropItem ""
  States
  {{
  Death:
  XDeath:
    TNT1 A 0 A_SpawnItemEx("OprlMonsterCorpse", 0, 0, 0, 0, 0, 0, 0, SXF_NOCHECKPOSITION | SXF_TRANSFERPOINTERS)
    Stop
  }}
}}

ACTOR OprlMonsterCorpse
{{
  +NOINTERACTION
  +NOBLOCKMAP
  DeathSound "imp/death"
  States
  {{
  Spawn:
    TROO I 8
    TROO J 8 A_Scream
    TROO K 6
    TROO L 6
    TROO M {max(s.monster_respawn_tics - 28, 0)}
    TROO M 0 {spawn_successor}
    Stop
  }}
}}

// Map things that place the first monsters at random points, then vanish.
ACTOR OprlMonsterSpawner {DOOMEDNUM["OprlMonsterSpawner"]}
{{
  +NOINTERACTION
  +NOBLOCKMAP
  RenderStyle None
  States
  {{
  Spawn:
    TNT1 A 1
    TNT1 A 0 {spawn_successor}
    Stop
  }}
}}
"""


# -- MAPINFO -------------------------------------------------------------------------------------------
def mapinfo(s: Scenario) -> str:
    return """\
gameinfo
{
  playerclasses = "OprlPlayer"
}

map MAP01 "Defend the line, acid"
{
  next = "MAP01"
  sky1 = "SKY1", 0
  nointermission
  noautosavehint
}
"""


# -- TEXTMAP (UDMF) ------------------------------------------------------------------------------------
def textmap(s: Scenario) -> str:
    """Three rectangular sectors side by side; two-sided blocking lines keep everyone in their corridor."""
    x1 = s.corridor_width
    x2 = x1 + s.gap
    x3 = x2 + s.monster_corridor_width
    length = s.corridor_length
    xs = [0, x1, x2, x3]
    out = ['namespace = "zdoom";', ""]
    # vertices: bottom row 0..3, top row 4..7
    for y in (0, length):
        for x in xs:
            out.append(f"vertex {{ x = {x:.1f}; y = {y:.1f}; }}")
    sides: list[str] = []
    lines: list[str] = []

    def side(sector: int, middle: str = "-") -> int:
        sides.append(f'sidedef {{ sector = {sector}; texturemiddle = "{middle}"; }}')
        return len(sides) - 1

    def wall(v1: int, v2: int, sector: int, texture: str) -> None:
        lines.append(f"linedef {{ v1 = {v1}; v2 = {v2}; sidefront = {side(sector, texture)}; blocking = true; }}")

    def fence(v1: int, v2: int, front: int, back: int) -> None:
        # Two-sided, passable for bullets and fireballs, blocking for players and monsters.
        lines.append(
            f"linedef {{ v1 = {v1}; v2 = {v2}; sidefront = {side(front)}; sideback = {side(back)}; "
            "twosided = true; blocking = true; }"
        )

    # Outer walls, clockwise so each sector lies on the right (front) side.
    wall(0, 4, 0, "STARTAN2")  # west wall of the agent's corridor
    for i, texture in zip(range(3), ("STARTAN2", "BRICK7", "STONE2"), strict=True):
        wall(4 + i, 5 + i, i, texture)  # north walls
        wall(1 + i, i, i, texture)  # south walls
    wall(7, 3, 2, "STONE2")  # east wall of the monsters' corridor
    fence(1, 5, 1, 0)
    fence(2, 6, 2, 1)
    out += sides + lines
    floors = [("NUKAGE1", s.acid_damage, s.acid_interval), ("FLAT5_4", 0, 0), ("FLOOR0_1", 0, 0)]
    for texture, damage, interval in floors:
        # a damage type of its own, so the player's "Normal" damage factor (fireballs) leaves the acid exact
        acid = (
            f' damageamount = {damage}; damageinterval = {interval}; damagetype = "Acid"; leakiness = 0;'
            if damage
            else ""
        )
        out.append(
            f'sector {{ heightfloor = 0; heightceiling = 128; texturefloor = "{texture}"; '
            f'textureceiling = "CEIL3_5"; lightlevel = 208;{acid} }}'
        )
    flags = "skill1 = true; skill2 = true; skill3 = true; skill4 = true; skill5 = true; single = true;"

    def thing(x: float, y: float, kind: str, angle: int = 0) -> None:
        out.append(f"thing {{ x = {x:.1f}; y = {y:.1f}; angle = {angle}; type = {kind}; {flags} }}")

    px, py = s.player_start
    thing(px, py, "1")
    for name, editor_number in (("clip", DOOMEDNUM["OprlClip"]), ("medkit", DOOMEDNUM["OprlMedkit"])):
        for item_x, item_y in s.item_spots[name]:
            thing(item_x, item_y, str(editor_number))
    for i in range(s.monsters):
        thing(s.monster_x, (i + 1) * length / (s.monsters + 1), str(DOOMEDNUM["OprlMonsterSpawner"]), 180)
    return "\n".join(out) + "\n"


# -- WAD and cfg ---------------------------------------------------------------------------------------
def wad_bytes(lumps: list[tuple[str, bytes]]) -> bytes:
    """A PWAD: 12-byte header, the lumps, then a 16-byte-per-entry directory (name padded to 8 bytes)."""
    body = b""
    directory = b""
    offset = 12
    for name, data in lumps:
        if len(name) > 8:
            raise ValueError(f"lump name {name!r} is longer than 8 characters")
        directory += struct.pack("<ii8s", offset, len(data), name.encode("ascii"))
        body += data
        offset += len(data)
    return struct.pack("<4sii", b"PWAD", len(lumps), offset) + body + directory


def game_cfg(s: Scenario, wad_name: str) -> str:
    """The ViZDoom config: buttons, game variables, rendering; the time limit is enforced by the env."""
    return f"""\
# Generated by envs/doom/scenario.py; do not edit.
doom_scenario_path = {wad_name}
doom_map = map01
doom_skill = {s.skill}
# one tic of slack past the env's own {s.episode_steps}-step limit, so truncation is ours, not the engine's
episode_timeout = {s.episode_tics + 1}
episode_start_time = 1
screen_resolution = RES_160X120
screen_format = GRAY8
render_hud = false
render_crosshair = false
render_weapon = true
render_decals = false
render_particles = false
render_effects_sprites = false
render_messages = false
render_corpses = true
available_buttons = {{ MOVE_FORWARD TURN_LEFT TURN_RIGHT ATTACK }}
available_game_variables = {{ HEALTH AMMO{PISTOL_SLOT} KILLCOUNT AMMO{CLIP_TALLY_SLOT} AMMO{MEDKIT_TALLY_SLOT} POSITION_X POSITION_Y ANGLE HITCOUNT }}
game_args = +sv_itemrespawn 1
mode = PLAYER
window_visible = false
sound_enabled = false
"""


def default_cache_dir() -> Path:
    """Where generated scenarios are kept: $OPRL_CACHE or ~/.cache/oprl, under doom/."""
    root = os.environ.get("OPRL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "oprl")
    return Path(root) / "doom"


def generate(s: Scenario) -> tuple[bytes, bytes]:
    """The scenario's WAD and .cfg contents: deterministic, so the same settings give byte-identical files."""
    lumps = [
        ("DECORATE", decorate(s).encode()),
        ("MAPINFO", mapinfo(s).encode()),
        ("MAP01", b""),
        ("TEXTMAP", textmap(s).encode()),
        ("ENDMAP", b""),
    ]
    return wad_bytes(lumps), game_cfg(s, WAD_NAME).encode()


WAD_NAME = "defend_line_acid.wad"
CFG_NAME = "defend_line_acid.cfg"


def build(s: Scenario, cache_dir: Path | None = None) -> Path:
    """Writes the scenario's WAD and .cfg into `cache_dir/<hash>/` and returns the .cfg path.

    The directory is keyed by a hash of the generated bytes, which are a function of the settings: the same
    settings reuse the files, changed settings (or a changed generator) get new ones. Files are written to a
    temporary name and renamed, so concurrent workers never read a half-written one. Cached files are
    compared with the generated bytes before use and rewritten when they differ: a corrupt WAD would crash
    the engine (a segmentation fault of the whole process, seen with ViZDoom 1.3.2), not raise an error.
    """
    wad, cfg = generate(s)
    key = hashlib.sha256(wad + cfg).hexdigest()[:16]
    directory = (cache_dir or default_cache_dir()) / key
    cfg_path = directory / CFG_NAME
    directory.mkdir(parents=True, exist_ok=True)
    for name, data in ((WAD_NAME, wad), (CFG_NAME, cfg)):
        path = directory / name
        try:
            if path.read_bytes() == data:
                continue
        except OSError:
            pass
        tmp = directory / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return cfg_path
