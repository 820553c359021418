"""A generator of varied English sentences for the synthetic corpus: statements, questions and exclamations in six
emotional wordings, with names, places, times, money, years and other numbers.

Every sentence comes in two forms: ``text`` as a person would write it ("Maya paid $12.50 at 7:30.") and ``spoken``
with every number written out as the words the speech engines are asked to say ("Maya paid twelve dollars and fifty
cents at seven thirty."). The engines read ``spoken``, so what they say and the transcript the aligner is given
agree word for word; ``text`` is what goes into the manifest, because callers send written text.

The list is a pure function of (n, seed) and prefix-stable: ``generate_sentences(n, s)[:m]`` equals
``generate_sentences(m, s)``, so a corpus can grow without renumbering what it already holds. Sentences are distinct
as long as the grammar allows (it allows far more than a corpus needs).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..text import normalise_transcript

KINDS: tuple[str, ...] = ("statement", "question", "exclamation")
EMOTIONS: tuple[str, ...] = ("neutral", "happy", "sad", "angry", "surprised", "fearful")
# Questions and exclamations are rarer than statements in speech, but common enough to be learnt.
_KIND_WEIGHTS = np.array([0.45, 0.3, 0.25])


@dataclass(frozen=True)
class Sentence:
    """One generated sentence: written ``text``, the same sentence with numbers as words (``spoken``), its kind
    ("statement" | "question" | "exclamation") and the emotion its wording expresses."""

    text: str
    kind: str
    emotion: str
    spoken: str


# --------------------------------------------------------------------------------------------- vocabulary

_FIRST = (
    "Maya Liam Olivia Noah Amara Ethan Sofia Lucas Zoe Mateo Priya Oscar Hannah Arjun Chloe Felix Aisha Daniel "
    "Ingrid Tomas Mei Samuel Fatima Hugo Grace Kenji Leila Owen Nadia Rafael Elena Marcus Yuki Isaac Clara Omar "
    "Rosa Victor Anika Jonah Beatrice Kwame Lucy Dmitri Harriet Diego Freya Malik Iris Theo Esther Niko Ruth "
    "Jamal Alice Sven Lena Pablo Margaret Ali Ivy Patrick Sunita Edward Carmen George Wendy Ravi Nora Tariq "
    "Emily Bruno Julia Frank Aurora Simon Greta Andre Molly Caleb"
).split()
_LAST = (
    "Smith Garcia Chen Okafor Novak Patel Johnson Kowalski Nguyen Brown Murphy Rossi Tanaka Singh Muller Lopez "
    "Walker Andersen Ibrahim Costa Fischer Kim Baker Silva Dubois Campbell Haddad Larsen Moreau Wright Sato "
    "Hughes Reyes Bianchi Price Evans Mensah Olsen Duarte Parker"
).split()
_CITIES = (
    "London Paris Tokyo Chicago Lagos Mumbai Berlin Toronto Sydney Madrid Cairo Lima Oslo Dublin Seoul Boston "
    "Vienna Nairobi Denver Lisbon Prague Austin Glasgow Montreal Athens Helsinki Manila Houston Edinburgh Rome"
).split()
_PLACES = (
    "kitchen|garden|station|library|office|market|beach|bakery|museum|hospital|airport|school|park|harbour|"
    "village|cinema|stadium|hotel lobby|bus stop|car park|back yard|old bridge|corner shop|post office|"
    "train platform|city hall|town square|basement|attic|forest|river bank|hallway|classroom|waiting room"
).split("|")
_THINGS = (
    "umbrella|letter|bicycle|laptop|guitar|suitcase|camera|notebook|kettle|jacket|ticket|map|lamp|phone|"
    "painting|wallet|piano|blanket|clock|radio|passport|backpack|mirror|package|key|violin|sandwich|"
    "photograph|telescope|basket|scarf|coffee mug|birthday card|toolbox|paper plane|garden hose"
).split("|")
_FOODS = (
    "pancakes|apples|noodles|cherries|cookies|oranges|dumplings|tomatoes|biscuits|grapes|potatoes|carrots|"
    "muffins|plums|strawberries|olives|peanuts|cupcakes|pears|sandwiches"
).split("|")
_ANIMALS = "dog cat horse parrot rabbit goat fox owl duck hamster tortoise pony".split()
_DAYS = "Monday Tuesday Wednesday Thursday Friday Saturday Sunday".split()
_MONTHS = "January February March April May June July August September October November December".split()
_COLOURS = "red blue green yellow purple orange silver golden black white".split()
_PAST = (
    "found|lost|fixed|painted|sold|borrowed|dropped|broke|cleaned|opened|carried|hid|wrapped|moved|bought|"
    "forgot|returned|packed|stole|delivered"
).split("|")
_ING = (
    "fixing|painting|cleaning|moving|carrying|hiding|opening|selling|packing|counting|building|checking|"
    "watching|reading|wrapping|repairing"
).split("|")
_HAPPY_ADJ = "wonderful amazing lovely brilliant fantastic perfect delightful beautiful".split()
_SAD_ADJ = "empty quiet grey lonely cold broken silent".split()
_ANGRY_ADJ = "ridiculous unacceptable outrageous useless careless absurd".split()
_SCARY_ADJ = "dark strange cold narrow empty silent".split()
_JOBS = "doctor teacher pilot chef nurse driver engineer farmer painter lawyer baker plumber".split()
_RELATIVES = "sister brother mother father aunt uncle cousin grandmother grandfather neighbour friend".split()

# --------------------------------------------------------------------------------------------- templates
# {slot} names a filler below; a trailing digit ({name2}) asks for a second, independent draw.

_TEMPLATES: dict[tuple[str, str], tuple[str, ...]] = {
    ("neutral", "statement"): (
        "The {thing} is in the {place}, next to the {thing2}.",
        "{name} takes the {hour} bus to {city} every {day}.",
        "The meeting with {name} starts at {clock} in room {count}.",
        "There are {count} {foods} left on the table in the {place}.",
        "My {relative} moved to {city} in {year}.",
        "{name} works as a {job} at the {place} near the {place2}.",
        "The shop sells {foods} for {money} a bag.",
        "About {percent} of the tickets were sold by {day}.",
        "{name} {past} the {thing} and left it by the {place}.",
        "The train to {city} leaves from platform {small} at {clock}.",
        "We moved the {colour} {thing} into the {place} on the {ordinal} of {month}.",
        "{name} {last} lives on the {ordinal} floor of a building in {city}.",
    ),
    ("neutral", "question"): (
        "Where did {name} put the {thing}?",
        "Is the {place} open on {day} mornings?",
        "Do you know what time the train to {city} leaves?",
        "Could you bring the {thing} to the {place} by {clock}?",
        "How many {foods} do we need for {count} people?",
        "Did {name} call about the {thing} yesterday?",
        "Which {place} is closer to the {place2}?",
        "What did your {relative} do in {year}?",
        "Is it true that the {thing} costs {money}?",
        "When does {name} finish work on {day}?",
    ),
    ("neutral", "exclamation"): (
        "Please put the {thing} back in the {place}!",
        "Remember to buy {foods} on the way home!",
        "Turn left at the {place} and keep going!",
        "Don't forget the meeting at {clock}!",
        "Call {name} before {day}!",
        "Bring {count} chairs to the {place}, please!",
        "Leave the {thing} on the desk for {name}!",
        "Meet me at the {place} in {city} on {day}!",
        "Pass the {foods} to {name}, please!",
    ),
    ("happy", "statement"): (
        "I'm so glad {name} finally {past} the {thing}.",
        "We had a {happy} time at the {place} with {name}.",
        "My {relative} just got a job as a {job} in {city}, and we're all thrilled.",
        "The {foods} at the {place} were absolutely {happy}.",
        "{name} won {money} in the raffle and bought everyone {foods}.",
        "It was the {happy} day of the year, and the sun was out over {city}.",
        "Honestly, this is the {happy} {thing} I have ever owned.",
        "We laughed all the way home from the {place} on {day}.",
    ),
    ("happy", "question"): (
        "Isn't it {happy} that {name} is coming to {city}?",
        "Did you see how happy {name} was with the {thing}?",
        "Shall we celebrate at the {place} on {day}?",
        "Can you believe we finished all {count} of them before {clock}?",
        "Wouldn't it be lovely to visit {city} again in {month}?",
        "Do you want to share some {foods} with me?",
    ),
    ("happy", "exclamation"): (
        "What a {happy} surprise, {name}!",
        "We did it, we really did it!",
        "Oh, I love this {colour} {thing}!",
        "Hooray, the {foods} are ready!",
        "Happy birthday, {name}, you're {count} today!",
        "This is the best {day} ever!",
        "Well done, {name}, that was {happy}!",
    ),
    ("sad", "statement"): (
        "I miss the old {place} where {name} used to work.",
        "The {place} felt so {sad} after everyone left.",
        "My {relative} never got to see {city} again.",
        "{name} lost the {thing} that {name2} gave us in {year}.",
        "It has been {count} years since we last spoke.",
        "I'm sorry, but the {animal} didn't make it through the winter.",
        "Nobody came to the {place} on {day}, not even {name}.",
        "We waited until {clock}, but the letter never arrived.",
    ),
    ("sad", "question"): (
        "Why did {name} have to leave so soon?",
        "Do you ever think about the {place} where we grew up?",
        "Will it always feel this {sad} without {name}?",
        "Is there really nothing left of the old {thing}?",
        "Why didn't anyone call me on {day}?",
        "Does your {relative} still remember {city}?",
    ),
    ("sad", "exclamation"): (
        "Oh no, not the {thing} too!",
        "I wish you were still here, {name}!",
        "It's all gone, every last bit of it!",
        "If only we had left before {clock}!",
        "Poor {name}, after all that hard work!",
        "I can't believe the old {place} is gone!",
        "Oh, {name}, I'm so sorry about your {animal}!",
        "We should have said goodbye to {name} in {city}!",
    ),
    ("angry", "statement"): (
        "I told you {count} times not to touch my {thing}.",
        "This is {angry}, the {place} was supposed to open at {clock}.",
        "{name} {past} my {thing} again without asking.",
        "I paid {money} for this, and it broke after a day.",
        "Someone left the {place} in a complete mess, and I'm sick of it.",
        "I have been waiting since {clock}, and nobody has even called.",
        "That is the last time I lend {name} my {thing}.",
    ),
    ("angry", "question"): (
        "Why on earth would you leave the {thing} in the {place}?",
        "Do you have any idea what time it is?",
        "Who keeps {ing} the {thing} without asking?",
        "How many times do I have to tell you, {name}?",
        "Are you seriously charging {money} for that?",
        "What were you thinking, {name}?",
    ),
    ("angry", "exclamation"): (
        "Stop {ing} my {thing} right now!",
        "Get out of the {place}!",
        "That's enough, {name}!",
        "Don't you dare touch that {thing} again!",
        "This is {angry}, absolutely {angry}!",
        "I want my {money} back, today!",
    ),
    ("surprised", "statement"): (
        "I can't believe {name} ran {count} miles before breakfast.",
        "Apparently the {thing} was hidden in the {place} the whole time.",
        "Wow, {name} {last} is the new {job} at the {place}.",
        "The old {thing} sold for {big} dollars at the auction.",
        "It turns out my {relative} lived in {city} until {year}.",
        "Out of nowhere, a {animal} walked right into the {place}.",
        "Believe it or not, about {percent} of them said yes.",
    ),
    ("surprised", "question"): (
        "Wait, {name} {past} the {thing} all alone?",
        "You mean the {place} has been closed since {year}?",
        "Really, {count} {foods} in one sitting?",
        "Is that a {animal} in the {place}?",
        "Did {name} really pay {money} for that {thing}?",
        "Since when does {name} live in {city}?",
        "What, the train leaves at {clock}?",
    ),
    ("surprised", "exclamation"): (
        "No way, you found the {thing}!",
        "Oh my goodness, it's {name}!",
        "Whoa, look at the size of that {animal}!",
        "You're kidding, {big} people came!",
        "What a shock, the {place} is empty!",
        "Goodness, it's already {clock}!",
    ),
    ("fearful", "statement"): (
        "I think someone is {ing} things in the {place}.",
        "I heard a strange noise behind the {place} at {clock}.",
        "The {place} was {scary}, and the lights kept flickering.",
        "I'm afraid {name} hasn't come back from the {place}.",
        "Something moved in the {place} when I turned off the lamp.",
        "We could hear footsteps above us for {count} minutes.",
        "I don't want to go into the {place} alone tonight.",
    ),
    ("fearful", "question"): (
        "Did you hear that noise in the {place}?",
        "What if {name} doesn't come back before {clock}?",
        "Is somebody standing behind the {thing}?",
        "Are you sure the door to the {place} is locked?",
        "Why is the {place} so {scary} tonight?",
        "Who left the {thing} outside my door?",
    ),
    ("fearful", "exclamation"): (
        "Run, {name}, get out of the {place}!",
        "Help, someone is in the {place}!",
        "Don't open that door!",
        "Quick, hide behind the {thing}!",
        "Watch out, the {animal} is loose!",
        "Please, don't leave me here alone!",
        "Somebody call {name}, there's smoke in the {place}!",
        "Get away from the {thing}, {name}!",
        "Oh no, the lights in the {place} just went out!",
        "Lock the door to the {place}, quickly!",
        "{name}, there's something moving behind the {thing}!",
    ),
}

_LEAD_INS: dict[str, tuple[str, ...]] = {
    "neutral": ("By the way,", "As usual,", "For the record,", "Just so you know,", "Okay,"),
    "happy": ("Oh,", "Guess what,", "Good news,", "Honestly,", "Yay,"),
    "sad": ("Sadly,", "I'm afraid", "Well,", "Oh dear,", "Honestly,"),
    "angry": ("Look,", "Seriously,", "Honestly,", "Listen,", "Come on,"),
    "surprised": ("Oh,", "Wow,", "Wait,", "Huh,", "Really,"),
    "fearful": ("Shh,", "Oh no,", "Listen,", "Quiet,", "Um,"),
}
_TAILS = (
    "this morning",
    "last night",
    "yesterday",
    "again",
    "on {day3}",
    "in {month3}",
    "after lunch",
    "last {day3}",
    "last week",
)


# --------------------------------------------------------------------------------------------- fillers


def _spoken_number(written: str) -> str:
    """The words a reader says for a written number, via the project's transcript normaliser."""
    return " ".join(normalise_transcript(written))


def _pick(rng: np.random.Generator, items: tuple[str, ...] | list[str]) -> str:
    return items[int(rng.integers(len(items)))]


def _clock(rng: np.random.Generator) -> str:
    hour, minute = int(rng.integers(1, 13)), int(rng.choice([0, 5, 10, 15, 20, 30, 40, 45, 50]))
    # No "a.m."/"p.m.": engines and aligner dictionaries disagree on how letters are said.
    return f"{hour}:{minute:02d}"


def _money(rng: np.random.Generator) -> str:
    currency = _pick(rng, ["$", "$", "£", "€"])
    if rng.random() < 0.5:
        return f"{currency}{int(rng.integers(2, 500))}"
    return f"{currency}{int(rng.integers(1, 100))}.{int(rng.integers(1, 100)):02d}"


_NUMERIC = {
    "count": lambda r: str(int(r.integers(2, 100))),
    "small": lambda r: str(int(r.integers(1, 13))),
    "big": lambda r: f"{int(r.integers(1, 100)) * 100 + int(r.integers(0, 10)) * 10:,}",
    "year": lambda r: str(int(r.integers(1950, 2030))),
    "clock": _clock,
    "money": _money,
    "percent": lambda r: f"{int(r.integers(5, 96))}%",
    "ordinal": lambda r: _ordinal(int(r.integers(1, 29))),
}
_WORDS = {
    "name": _FIRST,
    "last": _LAST,
    "city": _CITIES,
    "place": _PLACES,
    "thing": _THINGS,
    "foods": _FOODS,
    "animal": _ANIMALS,
    "day": _DAYS,
    "month": _MONTHS,
    "colour": _COLOURS,
    "past": _PAST,
    "ing": _ING,
    "happy": _HAPPY_ADJ,
    "sad": _SAD_ADJ,
    "angry": _ANGRY_ADJ,
    "scary": _SCARY_ADJ,
    "job": _JOBS,
    "relative": _RELATIVES,
    "hour": ("early", "late", "first", "last", "morning", "evening"),
}
_SLOT_RE = re.compile(r"\{([a-z]+)(\d?)\}")


def _ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _fill(template: str, rng: np.random.Generator) -> tuple[str, str]:
    """Fill every {slot}; returns (written, spoken). Equal slot tokens share one value, distinct ones differ."""
    written: dict[str, str] = {}
    spoken: dict[str, str] = {}
    for match in _SLOT_RE.finditer(template):
        token, slot = match.group(0), match.group(1)
        if token in written:
            continue
        if slot in _NUMERIC:
            value = _NUMERIC[slot](rng)
            written[token], spoken[token] = value, _spoken_number(value)
            continue
        choices = [w for w in _WORDS[slot] if w not in written.values()] or list(_WORDS[slot])
        written[token] = spoken[token] = _pick(rng, choices)
    out_w = _SLOT_RE.sub(lambda m: written[m.group(0)], template)
    out_s = _SLOT_RE.sub(lambda m: spoken[m.group(0)], template)
    return out_w, out_s


def _decorate(template: str, emotion: str, kind: str, rng: np.random.Generator) -> str:
    """Sometimes add a lead-in ("Wow, ...") or a time tail ("... last night."), for variety of length and rhythm.

    Only where it still reads naturally: no lead-in before a sentence that opens with its own interjection, only
    comma lead-ins before questions, and tails only on sentences that name no time and have no comma.
    """
    leads = [lead for lead in _LEAD_INS[emotion] if kind != "question" or lead.endswith(",")]
    if rng.random() < 0.3 and "," not in " ".join(template.split(" ")[:3]):
        lead = _pick(rng, leads)
        first = template[0].lower() + template[1:] if not template.startswith(("I ", "I'", "{")) else template
        template = f"{lead} {first}"
    timed = any(f"{{{slot}" in template for slot in ("clock", "day", "month", "year"))
    if kind != "exclamation" and rng.random() < 0.25 and not timed and "," not in template:
        template = f"{template[:-1]} {_pick(rng, _TAILS)}{template[-1]}"
    return template


def _capitalise(text: str) -> str:
    return text[:1].upper() + text[1:]


def generate_sentences(n: int, seed: int = 0) -> list[Sentence]:
    """``n`` distinct sentences (as far as the grammar allows), a pure and prefix-stable function of (n, seed)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E47]))
    out: list[Sentence] = []
    seen: set[str] = set()
    attempts = 0
    while len(out) < n:
        attempts += 1
        emotion = EMOTIONS[int(rng.integers(len(EMOTIONS)))]
        kind = KINDS[int(rng.choice(len(KINDS), p=_KIND_WEIGHTS))]
        template = _decorate(_pick(rng, _TEMPLATES[(emotion, kind)]), emotion, kind, rng)
        text, spoken = _fill(template, rng)
        text, spoken = _capitalise(text), _capitalise(spoken)
        # Repeats are redrawn; only if the grammar were exhausted (never at corpus sizes) are they let through.
        if text in seen and attempts < 50 * (n + 10):
            continue
        seen.add(text)
        out.append(Sentence(text=text, kind=kind, emotion=emotion, spoken=spoken))
    return out
