"""Tissue classes of named structures, and their display colours (after Fig. 9 of the paper).

The paper draws the skin surface green, the eroded (sub-fat) volume beige, muscles red, bones white
and grey, lungs purple and the intestine bright green. Names from the phantom, TotalSegmentator
and BodyParts3D are classified by keywords.
"""

from __future__ import annotations

import re

__all__ = ["CLASS_COLORS", "CLASS_ORDER", "TISSUE_LABELS", "tissue_class_of"]

#: display colour of each tissue class (RGB hex)
CLASS_COLORS = {
    "skin": "#2ecc40",        # green
    "fat": "#f5deb3",         # beige (wheat)
    "eroded": "#d8c3a5",      # beige, darker: the eroded (sub-fat) surface
    "muscle": "#e0282e",      # red
    "bone": "#f4f4f4",        # white
    "cartilage": "#a8a8a8",   # grey
    "lung": "#9b59b6",        # purple
    "intestine": "#7fff00",   # bright green
    "organ": "#ff9f1c",       # orange: liver, kidneys, spleen, heart...
    "vessel": "#ff4fa3",      # pink
    "other": "#4fc3f7",       # light blue: canal, cord, brain
}
CLASS_ORDER = tuple(CLASS_COLORS)

_RULES = [
    ("skin", r"^skin|body_skin|\bskin\b"),
    ("fat", r"fat"),
    ("eroded", r"fascia|eroded"),
    ("lung", r"lung"),
    ("intestine", r"bowel|colon|intestin|duodenum|rectum|sigmoid|caecum|cecum"),
    ("cartilage", r"cartilag|disc|menisc"),
    ("vessel", r"aorta|vena|artery|vein|portal|iliac_(artery|vena)|vessel"),
    ("bone", r"vertebra|rib|femur|hip|sacrum|skull|sternum|clavic|scapul|humerus|radius|ulna|"
             r"tibia|fibula|patella|mandible|coccyx|bone|pelvis|ilium|ischium|pubis|carpal|"
             r"tarsal|phalan|calcane"),
    ("muscle", r"muscle|gluteus|iliopsoas|psoas|autochthon|erector|multifidus|rectus|oblique|"
               r"quadratus|pectoral|trapez|latissim|deltoid|diaphragm|quadriceps|hamstring|"
               r"adductor|sartorius|gracilis|vastus|biceps|triceps|soleus|gastrocnem|"
               r"tibialis|semitend|semimemb|serratus|intercostal|brachi|sternocleid|iliacus"),
    ("organ", r"liver|kidney|spleen|stomach|pancrea|heart|bladder|gallbladder|adrenal|"
              r"prostate|uterus|thyroid|esophag|trachea|oesophag"),
    ("other", r"brain|cord|canal|csf|spinal"),
]


def tissue_class_of(name: str) -> str:
    """The tissue class of a structure name (``"other"`` when no keyword matches)."""
    lower = name.lower()
    for cls, pattern in _RULES:
        if re.search(pattern, lower):
            return cls
    return "other"


#: the label ids that tissue segmentation produces (and the phantom's ``tissue_labels``)
TISSUE_LABELS = {0: "background", 1: "skin", 2: "subcutaneous_fat", 3: "inner_body",
                 4: "muscle"}
BACKGROUND, SKIN, SUBCUTANEOUS_FAT, INNER_BODY, MUSCLE = range(5)
