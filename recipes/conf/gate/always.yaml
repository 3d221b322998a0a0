# Expert demonstrations (behaviour cloning): the expert acts and labels every step.
name: always
