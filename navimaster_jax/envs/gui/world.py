"""The data behind the simulated phone: installed apps and their home-screen layout, settings switches,
contacts and message threads, map places, files, the calculator display.

`make_world(seed)` draws everything from the seed, so two simulators with the same seed start from the
same phone; a task's setup then overrides the few fields it needs (e.g. Wi-Fi off for "turn on Wi-Fi").
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

#: Apps with real screens; every other app opens a generic page (a wrong-app click lands somewhere).
MAIN_APPS = ("Settings", "Maps", "Messages", "Calculator", "Files")
DECOY_APPS = (
    "Camera", "Chrome", "Phone", "Mail", "Calendar", "Clock", "Music", "Weather",
    "Notes", "Photos", "Store", "Contacts", "Video", "News", "Wallet", "Fitness",
)  # fmt: skip
APP_COLORS: dict[str, tuple[int, int, int]] = {
    "Settings": (96, 125, 139), "Maps": (52, 168, 83), "Messages": (26, 115, 232),
    "Calculator": (255, 112, 67), "Files": (251, 188, 4), "Camera": (66, 66, 66),
    "Chrome": (219, 68, 55), "Phone": (15, 157, 88), "Mail": (234, 67, 53),
    "Calendar": (66, 133, 244), "Clock": (63, 81, 181), "Music": (233, 30, 99),
    "Weather": (3, 169, 244), "Notes": (255, 193, 7), "Photos": (156, 39, 176),
    "Store": (0, 150, 136), "Contacts": (121, 85, 72), "Video": (244, 67, 54),
    "News": (63, 81, 181), "Wallet": (0, 105, 92), "Fitness": (139, 195, 74),
}  # fmt: skip
SWITCHES = ("wifi", "bluetooth", "airplane", "dark_theme", "location")
SWITCH_NAMES = {
    "wifi": "Wi-Fi", "bluetooth": "Bluetooth", "airplane": "Airplane mode",
    "dark_theme": "Dark theme", "location": "Use location",
}  # fmt: skip
FIRST_NAMES = (
    "Alice", "Bob", "Carol", "David", "Emma", "Frank", "Grace", "Henry", "Iris", "Jack",
    "Karen", "Leo", "Maria", "Nina", "Oscar", "Paul", "Quinn", "Rosa", "Sam", "Tina",
)  # fmt: skip
SNIPPETS = (
    "See you tomorrow!", "Thanks a lot", "Can you call me?", "On my way", "Sounds good",
    "Where are you?", "Happy birthday!", "Did you get the file?", "Lunch at noon?", "ok",
)  # fmt: skip
PLACE_KINDS = {
    "cafe": ("Blue Bottle Cafe", "Corner Cafe", "Cafe Luna", "Morning Brew Cafe", "Daily Grind Cafe"),
    "restaurant": ("Golden Dragon", "Pasta House", "Taco Loco", "Sushi Zen", "The Burger Joint"),
    "pharmacy": ("City Pharmacy", "Green Cross Pharmacy", "Health Plus Pharmacy"),
    "gas station": ("Shell Station", "QuickFuel Gas Station", "Metro Gas Station"),
    "museum": ("Museum of Art", "Science Museum", "History Museum"),
    "park": ("Central Park", "Riverside Park", "Oak Hill Park"),
    "supermarket": ("FreshMart Supermarket", "Green Grocer", "ValueMart Supermarket"),
}
STREETS = ("Main St", "Oak Ave", "Pine Rd", "Elm St", "Lake Blvd", "Hill St", "Park Ln", "River Rd")
FILE_STEMS = (
    "report", "invoice", "budget", "notes", "resume", "photo", "scan", "recipe", "ticket", "contract",
    "slides", "draft", "menu", "receipt", "schedule", "poster", "letter", "summary", "plan", "song",
)  # fmt: skip
FILE_EXTS = (".pdf", ".jpg", ".docx", ".png", ".txt", ".mp3", ".xlsx", ".zip")


@dataclasses.dataclass
class Place:
    name: str
    kind: str
    address: str
    rating: float
    minutes: int  # driving time shown on the directions page


@dataclasses.dataclass
class FileItem:
    name: str
    size_kb: int
    date: str


@dataclasses.dataclass
class WorldState:
    """Mutable phone state. Tasks read it to decide success; screens read it to draw.

    Attributes:
      home_pages: app names on each launcher page (grid order), `dock` the 4 dock apps.
      switches: settings switch name -> on.
      contacts: conversation list order (most recent first); `threads` contact -> [(from_me, text)].
      sent: (contact, text) pairs sent during the episode.
      places: all map places; `saved_places` names saved during the episode; `last_query` the latest
        completed Maps search ("" before any).
      files: file list (sorted by name); `deleted` names removed during the episode.
      calc_expr: the calculator display; `calc_done` True right after "=" produced a result.
    """

    home_pages: list[list[str]]
    dock: list[str]
    switches: dict[str, bool]
    contacts: list[str]
    threads: dict[str, list[tuple[bool, str]]]
    places: list[Place]
    files: list[FileItem]
    sent: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    saved_places: list[str] = dataclasses.field(default_factory=list)
    last_query: str = ""
    deleted: list[str] = dataclasses.field(default_factory=list)
    calc_expr: str = ""
    calc_done: bool = False

    def copy(self) -> WorldState:
        return copy.deepcopy(self)

    def app_page(self, app: str) -> int | None:
        """Launcher page holding `app` (-1 for the dock), None if not installed."""
        if app in self.dock:
            return -1
        for i, page in enumerate(self.home_pages):
            if app in page:
                return i
        return None

    def place(self, name: str) -> Place | None:
        for p in self.places:
            if p.name == name:
                return p
        return None

    def search_places(self, query: str) -> list[Place]:
        """Places whose kind or name contains every query word (case-insensitive), best rated first."""
        words = query.lower().split()
        if not words:
            return []
        hits = [p for p in self.places if all(w in f"{p.name} {p.kind}".lower() for w in words)]
        # a singular/plural slip ("cafes") still finds the kind, as a real search box would
        if not hits:
            stem = [w.rstrip("s") for w in words]
            hits = [p for p in self.places if all(w in f"{p.name} {p.kind}".lower() for w in stem)]
        return sorted(hits, key=lambda p: (-p.rating, p.name))


def make_world(seed: int, apps_per_page: int = 12) -> WorldState:
    """Draws a phone's initial state from `seed`.

    Args:
      seed: any non-negative int.
      apps_per_page: launcher grid capacity per page (4 columns).

    Returns:
      A fresh WorldState.
    """
    rng = np.random.default_rng(seed)
    apps = list(MAIN_APPS + DECOY_APPS)
    rng.shuffle(apps)
    dock, rest = apps[:4], apps[4:]
    pages = [rest[i : i + apps_per_page] for i in range(0, len(rest), apps_per_page)]
    switches = {s: bool(rng.random() < 0.5) for s in SWITCHES}
    switches["airplane"] = False  # most phones are not in airplane mode

    contacts = list(rng.permutation(FIRST_NAMES))
    threads = {}
    for c in contacts:
        n = int(rng.integers(1, 4))
        threads[c] = [
            (bool(rng.random() < 0.5), str(SNIPPETS[int(rng.integers(len(SNIPPETS)))])) for _ in range(n)
        ]

    places = []
    for kind, names in PLACE_KINDS.items():
        for name in names:
            street = STREETS[int(rng.integers(len(STREETS)))]
            places.append(
                Place(
                    name,
                    kind,
                    f"{int(rng.integers(1, 999))} {street}",
                    round(float(rng.uniform(3.2, 4.9)), 1),
                    int(rng.integers(3, 40)),
                )
            )

    names: set[str] = set()
    while len(names) < 28:
        stem = FILE_STEMS[int(rng.integers(len(FILE_STEMS)))]
        names.add(f"{stem}_{int(rng.integers(1, 40)):02d}{FILE_EXTS[int(rng.integers(len(FILE_EXTS)))]}")
    files = [
        FileItem(
            n,
            int(rng.integers(12, 9000)),
            f"{['Jan', 'Feb', 'Mar', 'Apr', 'May', 'Jun'][int(rng.integers(6))]} {int(rng.integers(1, 29))}",
        )
        for n in sorted(names)
    ]
    return WorldState(pages, dock, switches, contacts, threads, places, files)
