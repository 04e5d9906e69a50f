"""The learning environment (paper Fig. 5): a functional, gymnax-style core over the engagement, and
a Gymnasium face for the ecosystem. Built on evade.engagement."""
