"""The learning environment (paper Fig. 5): a functional, gymnax-style core over the engagement
(`env`: observation, action, reward), the virtual engagement of the prospective reward (`virtual`,
Fig. 6), randomised engagements (`randomize`), and a Gymnasium face for the ecosystem (`gym`).
Built on evade.engagement."""
