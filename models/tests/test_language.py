import unittest

import numpy as np

from mowam_ref.language import HashingEmbedder, slug, token_id, words


class LanguageTest(unittest.TestCase):
    def test_token_ids_are_stable(self):
        # Golden values: changing the hash would silently change every bundle's embeddings.
        self.assertEqual([token_id(w) for w in words("Pick up the RED cube!")], [3576, 2848, 540, 220, 288])

    def test_slug(self):
        self.assertEqual(slug("Push the blue block, to the left."), "push_the_blue_block_to_the_left")

    def test_padded_and_filled(self):
        e = HashingEmbedder(16, 64)
        lang, mask = e.embed("pick up the red cube", fill=False)
        self.assertEqual((lang.dtype, lang.shape, mask.dtype), (np.float32, (16, 64), np.bool_))
        self.assertEqual(mask.tolist(), [True] * 5 + [False] * 11)
        self.assertTrue(np.all(lang[5:] == 0))
        full, full_mask = e.embed("pick up the red cube", fill=True)
        self.assertTrue(full_mask.all())
        np.testing.assert_array_equal(full[:5], lang[:5])
        # Cycled words carry their own position code, so token 5 is not a copy of token 0.
        self.assertFalse(np.array_equal(full[5], full[0]))
        self.assertTrue(np.all(np.abs(full).sum(axis=1) > 0))

    def test_deterministic(self):
        a = HashingEmbedder(16, 64).embed("reach the green ball", fill=False)[0]
        b = HashingEmbedder(16, 64).embed("reach the green ball", fill=False)[0]
        np.testing.assert_array_equal(a, b)
        self.assertFalse(np.array_equal(a, HashingEmbedder(16, 64).embed("reach the red ball", fill=False)[0]))


if __name__ == "__main__":
    unittest.main()
